"""SToRM's pseudo-supervision (§III-C): attention received in the LLM's last decoder layer, all tokens.

An all-token pass through the frozen LLM; from the last decoder block's attention matrix A [S, S]
(rows = queries, columns = keys), averaged over heads, the pseudo importance of token j is the mean of
column j over the query positions (text and visual). The labels of the T*N visual tokens supervise
the importance predictor: L_score = l1(pseudo_labels, scores) (computed by the reducer).

Our choices where the paper is silent (docs storm-notes), set by `PseudoLabelRecipe`:
* heads are averaged first; padded text positions are not queries;
* causal mask: key j is visible to the queries i >= j only, so the literal column mean (over all S
  queries, masked entries 0) favours early = older frames by construction. Default "visible" divides
  each column sum by the number of real queries that can see j; "all" is the literal mean;
* normalisation: default "sum1" rescales each sample's visual labels to sum 1 (a distribution over the
  visual tokens, on the ~1/S scale of raw attention means that lambda = 50 suits); "mean1" to mean 1;
  "none" keeps raw values.

How it is computed without eager attention: SDPA stays on in every layer. A forward pre-hook on the
last layer's self-attention captures its input (the normed hidden states) and its rotary embeddings;
`LastLayerAttention.probabilities()` then recomputes only that layer's attention from q_proj / k_proj
(+ q_norm / k_norm if the family has them) and the module's own RoPE function, one head at a time.
Tests compare it with a fully eager pass (`output_attentions=True`).

    frames [B, T*N, ...], text [B, L] -> pseudo_labels [B, T*N] float32
    a bank's samples [S]              -> sample_labels [S, T*N] float32 (in batches)
"""

from __future__ import annotations

import sys

import torch
from torch import Tensor, nn

from tokenbench.model.llm import decoder_layers
from tokenbench.model.mllm import DrivingMLLM

from .data import FeatureBank, SampleSet


class LastLayerAttention:
    """Context manager capturing the last decoder layer's attention input; see the module docstring."""

    def __init__(self, llm: nn.Module) -> None:
        self.attn = decoder_layers(llm)[-1].self_attn
        self.hidden: Tensor | None = None
        self.position_embeddings: tuple[Tensor, Tensor] | None = None
        self._handle = None

    def _hook(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        self.hidden = kwargs["hidden_states"] if "hidden_states" in kwargs else args[0]
        self.position_embeddings = kwargs.get("position_embeddings")
        if self.position_embeddings is None:
            raise RuntimeError(
                f"{type(module).__name__} was called without position_embeddings; "
                "this LLM family is not supported by the last-layer hook"
            )

    def __enter__(self) -> LastLayerAttention:
        self._handle = self.attn.register_forward_pre_hook(self._hook, with_kwargs=True)
        return self

    def __exit__(self, *exc) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None

    def _heads(self, proj: nn.Module, norm_name: str) -> Tensor:
        h = self.hidden
        b, s, _ = h.shape
        x = proj(h).view(b, s, -1, self.attn.head_dim)
        norm = getattr(self.attn, norm_name, None)
        if norm is not None:  # Qwen3-style q_norm / k_norm act per head before RoPE
            x = norm(x)
        return x.transpose(1, 2)  # [B, heads, S, Dh]

    @torch.no_grad()
    def head_mean_probabilities(self) -> Tensor:
        """The last layer's causal attention probabilities, averaged over heads: [B, S, S]."""
        if self.hidden is None or self.position_embeddings is None:
            raise RuntimeError("no forward pass was captured")
        q = self._heads(self.attn.q_proj, "q_norm")
        k = self._heads(self.attn.k_proj, "k_norm")
        rope = sys.modules[type(self.attn).__module__].apply_rotary_pos_emb
        cos, sin = self.position_embeddings
        q, k = rope(q, k, cos, sin)
        groups = q.shape[1] // k.shape[1]
        s = q.shape[2]
        causal = torch.ones(s, s, dtype=torch.bool, device=q.device).tril()
        total = torch.zeros(q.shape[0], s, s, dtype=torch.float32, device=q.device)
        for head in range(q.shape[1]):
            scores = (q[:, head].float() @ k[:, head // groups].float().transpose(-1, -2)) * self.attn.scaling
            total += torch.softmax(scores.masked_fill(~causal, float("-inf")), dim=-1)
        return total / q.shape[1]


def column_means(probs: Tensor, query_valid: Tensor, causal: str = "visible") -> Tensor:
    """probs [B, S, S] (rows = queries), query_valid [B, S] bool -> attention received per key [B, S]."""
    valid = query_valid.to(probs.dtype)
    colsum = (probs * valid.unsqueeze(-1)).sum(dim=1)
    if causal == "visible":  # real queries i >= j: reverse cumulative count
        denom = valid.flip(1).cumsum(1).flip(1)
    elif causal == "all":
        denom = valid.sum(dim=1, keepdim=True).expand_as(colsum)
    else:
        raise ValueError(f"unknown causal treatment {causal!r} (choose visible or all)")
    return colsum / denom.clamp_min(1.0)


def normalise_labels(labels: Tensor, how: str = "sum1") -> Tensor:
    if how == "sum1":
        return labels / labels.sum(dim=1, keepdim=True).clamp_min(1e-12)
    if how == "mean1":
        return labels / labels.mean(dim=1, keepdim=True).clamp_min(1e-12)
    if how == "none":
        return labels
    raise ValueError(f"unknown pseudo-label normalisation {how!r} (choose sum1, mean1 or none)")


@torch.no_grad()
def pseudo_labels(
    model: DrivingMLLM,
    frames,
    text_ids: Tensor,
    text_mask: Tensor,
    causal: str = "visible",
    normalise: str = "sum1",
) -> Tensor:
    """All-token pass of `model` (its reducer must keep every token) -> visual pseudo-labels [B, T*N]."""
    if model.reducer.keeps_count:
        raise ValueError(f"pseudo-labels need an all-token pass; the model's reducer is {model.reducer.id!r}")
    with LastLayerAttention(model.llm) as hook:
        inputs = model.llm_inputs(frames, text_ids, text_mask)
        from tokenbench.model.llm import run_decoder

        run_decoder(model.llm, inputs.inputs_embeds, inputs.position_ids, inputs.attention_mask)
        probs = hook.head_mean_probabilities()
    k = inputs.visual_count
    query_valid = torch.cat([torch.ones_like(inputs.text_mask[:, :1]).expand(-1, k), inputs.text_mask], dim=1)
    received = column_means(probs, query_valid, causal)
    return normalise_labels(received[:, :k], normalise)


def sample_labels(
    model: DrivingMLLM,
    bank: FeatureBank,
    samples: SampleSet,
    causal: str = "visible",
    normalise: str = "sum1",
    batch: int = 16,
    progress: bool = False,
) -> Tensor:
    """Pseudo-labels [S, T*N] of every sample of a SampleSet over a FeatureBank's frames, `batch` samples
    per all-token pass (each caller keeps its own: batched float sums need not match bit for bit across
    batch sizes, and cached labels must reproduce)."""
    from tqdm import tqdm

    out = []
    for start in tqdm(range(0, len(samples), batch), desc="pseudo-labels", disable=not progress, leave=False):
        idx = torch.arange(start, min(start + batch, len(samples)))
        ids, mask = samples.text_ids[idx], samples.text_mask[idx]
        out.append(pseudo_labels(model, bank.window(samples.frame_index[idx]), ids, mask, causal, normalise))
    return torch.cat(out).float()
