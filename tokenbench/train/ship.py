"""Ship trained weights as package assets: `python -m tokenbench.train.ship SRC [--profile default]`.

Copies every checkpoint of a weights directory (as `tokenbench train --out SRC` wrote it) into
`tokenbench/assets/weights/<profile>/`, storing floating-point tensors as float16 to keep the package
small (they are loaded back into the float32 model; the stored config hash is unchanged), together with
the open-loop reports and a `config.json` naming the profile's config hash. Existing files are kept.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from tokenbench.atomic import atomic_path, atomic_write_text
from tokenbench.profiles import get_profile

from .checkpoints import read_meta
from .weights_dirs import PACKAGED_WEIGHTS


def as_shipped(model: torch.nn.Module) -> torch.nn.Module:
    """`model` with every floating-point tensor a checkpoint stores (the state dict: parameters and
    persistent buffers, not e.g. RoPE's recomputed frequencies) rounded through float16, in place, as
    `ship` stores them: a pilot's float32 weights then drive as the shipped weights would."""
    with torch.no_grad():
        for tensor in model.state_dict().values():
            if tensor.is_floating_point():
                tensor.copy_(tensor.half().float())
    return model


def ship(src: Path, profile: str = "default", dest: Path | None = None) -> Path:
    prof = get_profile(profile)
    src = Path(src)
    dest = Path(dest) if dest is not None else PACKAGED_WEIGHTS / prof.name
    for ckpt in sorted(src.rglob("*.safetensors")):
        read_meta(ckpt)  # a tokenbench checkpoint, or this raises
        out = dest / ckpt.relative_to(src)
        if out.exists():
            continue
        with safe_open(str(ckpt), framework="pt") as fh:
            header = fh.metadata()
        tensors = {k: (v.half() if v.is_floating_point() else v) for k, v in load_file(str(ckpt)).items()}
        with atomic_path(out) as tmp:
            save_file(tensors, tmp, metadata={**header, "stored_dtype": str(torch.float16)})
        report = ckpt.with_suffix(".json")
        if report.exists():
            shutil.copyfile(report, out.with_suffix(".json"))
    atomic_write_text(
        dest / "config.json",
        json.dumps(
            {
                "profile": prof.name,
                "profile_config_hash": prof.config_hash(),
                "stored_dtype": "float16",
                "source": "tokenbench train --profile " + prof.name,
            },
            indent=1,
        )
        + "\n",
    )
    return dest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("src", type=Path)
    parser.add_argument("--profile", default="default")
    args = parser.parse_args()
    print(ship(args.src, args.profile))


if __name__ == "__main__":
    main()
