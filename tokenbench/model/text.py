"""Instruction tokenizer: SentencePiece (as SToRM §III-A and LMDrive use), trained on the instruction bank.

The shipped model `tokenbench/model/assets/instructions.model` is trained on every instruction
paraphrase the simulator can show (`tokenbench.sim.instructions.all_instruction_texts()`), with byte
fallback so any text (a misleading or user-typed instruction) still encodes. Rebuild it with
`python -m tokenbench.model.text` (the result is deterministic for a given bank).

    encode(texts, max_len) -> ids  long [B, L]  (right-padded with `pad_id`, truncated to max_len)
                              mask bool [B, L]  True on real tokens

Ids index the LLM's own embedding table, so the LLM vocabulary must cover `vocab_size`. With a Hugging
Face checkpoint that ships its own tokenizer (`--llm PATH`), that tokenizer is used instead
(`HFTextTokenizer`), so ids mean what the checkpoint's embeddings were trained on.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Protocol

import sentencepiece as spm
import torch
from torch import Tensor

from tokenbench.atomic import atomic_write_bytes

ASSET = Path(__file__).resolve().parent / "assets" / "instructions.model"
PAD_ID, UNK_ID, BOS_ID, EOS_ID = 0, 1, 2, 3
DEFAULT_VOCAB = 512  # 256 byte pieces + 4 specials + the bank's word pieces; = the proxy LLMs' vocab


class TextTokenizer(Protocol):
    vocab_size: int
    pad_id: int

    def encode(self, texts: Sequence[str], max_len: int) -> tuple[Tensor, Tensor]: ...


def pad_batch(pieces: Sequence[Sequence[int]], max_len: int, pad_id: int) -> tuple[Tensor, Tensor]:
    """Right-pad / truncate id lists to [B, max_len]; every row keeps at least one token."""
    if max_len < 1:
        raise ValueError(f"max_len must be >= 1, got {max_len}")
    ids = torch.full((len(pieces), max_len), pad_id, dtype=torch.long)
    mask = torch.zeros((len(pieces), max_len), dtype=torch.bool)
    for row, seq in enumerate(pieces):
        seq = list(seq)[:max_len]
        if not seq:
            raise ValueError("an instruction encoded to zero tokens (empty text?)")
        ids[row, : len(seq)] = torch.tensor(seq, dtype=torch.long)
        mask[row, : len(seq)] = True
    return ids, mask


def trim_padding(ids: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Drop the trailing columns that are padding in every row: (ids, mask) [B, L] -> [B, L'], L' <= L.

    Exact for the driving MLLM (text after the visual tokens, causal mask, head reading the last real
    token): padding only ever comes after what is read. It matters for speed: with no padding left, the
    attention mask is all ones and transformers can use SDPA's causal kernel instead of a materialised
    4-D mask (the default profile's all-token step without its encoder: about 1.25x faster on one core,
    benchmarks/test_padding_bench.py).
    """
    if ids.shape != mask.shape or mask.dim() != 2:
        raise ValueError(f"ids and mask must both be [B, L], got {tuple(ids.shape)} and {tuple(mask.shape)}")
    real = mask.any(dim=0).nonzero()
    if real.numel() == 0:
        raise ValueError("trim_padding: every text position is padding")
    keep = int(real.max()) + 1
    return ids[:, :keep], mask[:, :keep]


class SentencePieceTokenizer:
    """Our instruction tokenizer. Each instruction is encoded as [BOS] pieces (no EOS)."""

    pad_id = PAD_ID

    def __init__(self, model_path: Path | str = ASSET) -> None:
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"SentencePiece model {path} not found; build it with `python -m tokenbench.model.text`"
            )
        self.path = path
        self.sp = spm.SentencePieceProcessor(model_file=str(path))
        self.vocab_size = int(self.sp.get_piece_size())

    def encode(self, texts: Sequence[str], max_len: int) -> tuple[Tensor, Tensor]:
        if isinstance(texts, str):
            raise TypeError("encode takes a list of texts, not one string")
        pieces = [[BOS_ID, *self.sp.encode(t.strip().lower())] for t in texts]
        return pad_batch(pieces, max_len, PAD_ID)

    def decode(self, ids: Sequence[int]) -> str:
        return self.sp.decode([i for i in ids if i not in (PAD_ID, BOS_ID, EOS_ID)])


class HFTextTokenizer:
    """A Hugging Face checkpoint's own tokenizer (used with `--llm PATH` when the folder has one)."""

    def __init__(self, path: Path | str) -> None:
        from transformers import AutoTokenizer

        self.tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
        self.vocab_size = len(self.tok)
        pad = self.tok.pad_token_id
        self.pad_id = int(pad if pad is not None else (self.tok.eos_token_id or 0))

    def encode(self, texts: Sequence[str], max_len: int) -> tuple[Tensor, Tensor]:
        pieces = [self.tok(t.strip(), add_special_tokens=True)["input_ids"] for t in texts]
        return pad_batch(pieces, max_len, self.pad_id)


def train_tokenizer(texts: Iterable[str], out: Path | str, vocab_size: int = DEFAULT_VOCAB) -> Path:
    """Train the unigram SentencePiece model on `texts` and write it to `out` (deterministic)."""
    sentences = sorted({t.strip().lower() for t in texts if t.strip()})
    if not sentences:
        raise ValueError("train_tokenizer needs at least one non-empty text")
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(sentences),
        model_writer=buf,
        vocab_size=vocab_size,
        model_type="unigram",
        byte_fallback=True,
        hard_vocab_limit=False,
        character_coverage=1.0,
        num_threads=1,
        pad_id=PAD_ID,
        unk_id=UNK_ID,
        bos_id=BOS_ID,
        eos_id=EOS_ID,
        minloglevel=2,
    )
    out = Path(out)
    atomic_write_bytes(out, buf.getvalue())
    return out


def main() -> None:  # python -m tokenbench.model.text : rebuild the shipped asset from the bank
    from tokenbench.sim.instructions import all_instruction_texts

    path = train_tokenizer(all_instruction_texts(), ASSET)
    print(f"wrote {path} (vocab {SentencePieceTokenizer(path).vocab_size})")


if __name__ == "__main__":
    main()
