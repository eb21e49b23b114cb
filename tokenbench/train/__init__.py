"""Training the shared driving MLLM: stages, recipe, pseudo-labels, checkpoints, open-loop evaluation.

    from tokenbench.train import ensure_trained, weights_dir
    root = ensure_trained("default", ["storm", "random"], "finetune")   # trains only what is missing
    weights_dir("default")   # packaged weights if shipped, else $TOKENBENCH_HOME/<profile>
    load_mllm("default", "storm", 120, weights=root)   # the trained DrivingMLLM (train/loading.py)
    # What the shipped weights lack (another budget, --llm) is trained in $TOKENBENCH_HOME/<profile>,
    # beside a copy of them; ensure_trained returns that folder. The package folder is never written.

See tokenbench/train/pipeline.py for the stages and docs/model.md for the recipe and the numbers.
"""

from .checkpoints import CheckpointError
from .loading import load_mllm
from .pipeline import ensure_trained
from .recipe import Recipe
from .weights_dirs import default_data_dir as data_dir
from .weights_dirs import default_weights_dir as weights_dir
from .weights_dirs import is_packaged

__all__ = [
    "CheckpointError", "Recipe", "data_dir", "ensure_trained", "is_packaged", "load_mllm", "weights_dir",
]
