"""Where does a model agent part from the expert? Drive one route with the model and, at every step,
ask the privileged expert what it would do in the same state (the model's waypoints drive; the
expert's are only logged). A closed-loop diagnostic: open-loop errors average over easy steps, this
shows the steps where the two disagree before an infraction.

    python scripts/compare_with_expert.py --reducer all --track long --route l01 --seed 1 [--every 4]

Prints, per logged step: speed (m/s), the instruction shown, and the model's / expert's waypoints 1, 5
and 10 (ego frame, metres, x forward / y left), then the route's termination and DS.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from tokenbench.agent import build_model_policy  # noqa: E402
from tokenbench.sim.dagger import ExpertLabelledPolicy  # noqa: E402
from tokenbench.sim.episode import run_route  # noqa: E402
from tokenbench.sim.tracks import load_track, select_routes  # noqa: E402

SHOWN = [0, 4, 9]  # waypoints 1, 5, 10 (0.25 s, 1.25 s, 2.5 s ahead)


class ModelWithExpertLog(ExpertLabelledPolicy):
    """Drives with the model; logs what the expert would output at the same observation."""

    def reset(self, route, episode_seed: int = 0) -> None:
        super().reset(route, episode_seed=episode_seed)
        self.log: list[tuple[int, float, str, np.ndarray, np.ndarray]] = []

    def act(self, obs):
        model_wp = super().act(obs)
        self.log.append((obs.step, float(obs.speed), obs.instruction, model_wp[SHOWN], self.label[SHOWN]))
        return model_wp


def fmt(wp: np.ndarray) -> str:
    return " ".join(f"({x:5.1f},{y:5.1f})" for x, y in wp)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reducer", default="all")
    ap.add_argument("--budget", type=int, default=None)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", default=None, help="weights directory (default: the shipped ones)")
    ap.add_argument("--track", default="long")
    ap.add_argument("--route", required=True, help="route id, e.g. l01")
    ap.add_argument("--seed", type=int, default=0, help="seed offset (run r of tokenbench run uses seed + r)")
    ap.add_argument("--every", type=int, default=4, help="log every k-th step (and the last 5)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    route = select_routes(load_track(args.track), [args.route], args.track)[0]
    model = build_model_policy(args.reducer, args.budget, profile=args.profile, weights=args.weights)
    policy = ModelWithExpertLog(model)
    result = run_route(route, policy, seed_offset=args.seed)
    print(f"{'step':>4} {'speed':>5}  model wp1/5/10 | expert wp1/5/10  instruction")
    rows = policy.log[:: max(1, args.every)] + policy.log[-5:]
    for step, speed, text, m, e in sorted({r[0]: r for r in rows}.values(), key=lambda r: r[0]):
        print(f"{step:4d} {speed:5.1f}  {fmt(m)} | {fmt(e)}  {text}")
    print(f"{route.id}: {result.termination} after {result.steps} steps, "
          f"DS {result.ds:.1f} RC {result.rc:.1f}")


if __name__ == "__main__":
    main()
