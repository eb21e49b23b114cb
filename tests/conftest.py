"""Shared test set-up: headless rendering and one CPU thread (this is a shared 2-core VM)."""

import os

os.environ["SDL_VIDEODRIVER"] = "offscreen"  # `dummy` gives black frames in highway-env

import torch  # noqa: E402

torch.set_num_threads(1)
