"""Pilot: teach the all-token model that the other vehicles matter, with vehicle-free twin samples.

`scripts/probe_vehicle_response.py` found that the shipped model's plan barely changes when every other
vehicle is hidden from its sensors, where the expert's plan slows by several m/s: it drives from the
road and its speed (causal confusion, de Haan, Jayaraman & Levine, NeurIPS 2019: a cloned policy keys
on the cues that predict the expert most easily and ignores the cause). A counterfactual twin of each
training sample — the same state rendered with the vehicles hidden, labelled with what the expert
plans there (`tokenbench.sim.counterfactual`) — differs from its original in the vehicles alone, so the
only way to fit both is to read them.

The pilot is one more DAgger-style round, in two arms from the same start (the shipped all-token
model) on the same new data, the same steps, batch and seed:

    control   the round's own episodes: the shipped model drives, the expert labels every step
    twins     the same episodes plus their vehicle-free twins (each twin frame window is vehicle-free;
              its labels are the expert's in the vehicle-free state)

and a learnability check that is no recipe candidate (session 21):

    fit       the episodes and twins of `twins` less every `--every`-th episode, which it holds out,
              trained longer (`--steps`): can the model learn the twins' difference at all, on the
              pairs it trained on and on pairs it did not see?

Data: the recipe's DAgger collection (48 episodes per track of tiny, short, long; no control noise),
with the seed offsets a third round would take (102 + 2 x 3 cycles = 108). The optimiser is the
recipe's DAgger round (AdamW, lr 1e-3, batch 16, balanced over instruction kinds) for `--steps`. Only
the new round's data are trained on (the expert's and the earlier rounds' are not re-collected here),
so both arms may forget; the comparison is between the arms. A pilot, not the recipe: a result here
would have to be trained into every stage for every reducer and every row rerun to be adopted.

    python scripts/pilot_vehicle_twins.py collect --out OUT [--shard 0 --shards 2]   # one per process
    python scripts/pilot_vehicle_twins.py train --out OUT --arm control|twins|fit [--steps 600] [--every 8]
    python scripts/pilot_vehicle_twins.py drive --out OUT --arm A --track T [--runs 3] --json F
    python scripts/pilot_vehicle_twins.py probe --out OUT --arm A --track T --json F   # the vehicle probe
    python scripts/pilot_vehicle_twins.py pairs --out OUT --arm A|shipped [--every 8 --offset 0]  # open loop

Checkpoints (`OUT/arm-<arm>.safetensors`: projector, head, LLM) are safetensors with the arm, steps and
the source weights' hash in their metadata; a finished one is never retrained or overwritten. `drive`
and `probe` round every tensor through float16 first, as the shipped weights are stored.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from safetensors.torch import load_file, save_file  # noqa: E402
from tqdm import tqdm  # noqa: E402

from tokenbench.atomic import atomic_path, atomic_write_bytes  # noqa: E402
from tokenbench.model.mllm import DrivingMLLM  # noqa: E402
from tokenbench.profiles import get_profile  # noqa: E402
from tokenbench.sim import dataset  # noqa: E402
from tokenbench.sim.collect import CollectConfig, episode_plan, open_manifest  # noqa: E402
from tokenbench.sim.counterfactual import VehicleCounterfactualPolicy  # noqa: E402
from tokenbench.sim.episode import run_route  # noqa: E402
from tokenbench.sim.noise import NoiseConfig  # noqa: E402
from tokenbench.sim.spec import WAYPOINT_DT, WAYPOINTS  # noqa: E402
from tokenbench.train.balance import sample_weights  # noqa: E402
from tokenbench.train.checkpoints import load_prefixed, prefixed  # noqa: E402
from tokenbench.train.collect import load_all  # noqa: E402
from tokenbench.train.data import FeatureBank, FrameStore, SampleSet, encode_store  # noqa: E402
from tokenbench.train.loading import load_mllm  # noqa: E402
from tokenbench.train.recipe import Recipe  # noqa: E402
from tokenbench.train.ship import as_shipped  # noqa: E402
from tokenbench.train.weights_dirs import PACKAGED_WEIGHTS  # noqa: E402

ARMS = ("control", "twins", "fit")
PARTS = ("real", "free")
THIRD_ROUND = 3  # the seed offsets a third DAgger round would take
HORIZON_S = WAYPOINTS * WAYPOINT_DT


def recipe_and_profile(name: str) -> tuple[Recipe, object]:
    profile = get_profile(name)
    return Recipe.for_profile(profile), profile


def collect_configs(recipe: Recipe, track: str) -> dict[str, CollectConfig]:
    """The real and the vehicle-free collection of one track (distinct agents, so distinct hashes)."""
    d = recipe.dagger
    cycles = -(-d.episodes // 16)  # every track has 16 routes (tracks.py checks it)
    seed = d.seed + (THIRD_ROUND - 1) * cycles
    return {part: CollectConfig(track=track, seed=seed, noise=d.noise, agent=f"twins-{part}")
            for part in PARTS}


def data_dirs(out: Path, part: str) -> list[Path]:
    return sorted((out / "data").glob(f"shard*/{part}/*"))


class ExpertLabelledTwins(VehicleCounterfactualPolicy):
    """Drives with the learner, keeps the vehicle-free frames; `label` = the expert's plan (as DAgger)."""

    def reset(self, route, episode_seed: int = 0) -> None:
        super().reset(route, episode_seed=episode_seed)
        self.label = None

    def act(self, obs):
        wp = super().act(obs)
        self.label = self.log[-1].expert
        return wp


def twin_arrays(arrays: dict[str, np.ndarray], log) -> dict[str, np.ndarray]:
    """An episode's arrays with the frames and labels of its vehicle-free twin (same states, actions)."""
    if len(log) != arrays["speed"].shape[0]:
        raise RuntimeError(f"{len(log)} logged steps for an episode of {arrays['speed'].shape[0]}")
    return {**arrays, "rgb": np.stack([p.rgb_free for p in log]).astype(np.uint8),
            "bev": np.stack([p.bev_free for p in log]).astype(np.uint8),
            "waypoints": np.stack([p.expert_free for p in log]).astype(np.float32)}


def collect(args: argparse.Namespace) -> None:
    from tokenbench.agent import build_model_policy

    torch.set_num_threads(1)
    recipe, profile = recipe_and_profile(args.profile)
    learner = build_model_policy("all", profile=profile, weights=args.weights,
                                 seed=recipe.seed)
    policy = ExpertLabelledTwins(learner, keep_frames=True)
    jobs = []
    for track in recipe.data.tracks:
        configs = collect_configs(recipe, track)
        dirs = {part: args.out / "data" / f"shard{args.shard}" / part / track for part in PARTS}
        manifests = {part: open_manifest(dirs[part], configs[part]) for part in PARTS}
        done = manifests["free"].ids()  # free is written last: an episode listed there is complete
        plan = episode_plan(configs["real"], recipe.dagger.episodes)[args.shard :: args.shards]
        jobs += [(item, dirs, manifests) for item in plan if item[0] not in done]
    for (eid, route, offset), dirs, manifests in tqdm(jobs, desc=f"twins shard {args.shard}", unit="ep"):
        result, episode = run_route(route, policy, seed_offset=offset, record=True,
                                    noise=NoiseConfig(probability=recipe.dagger.noise))
        arrays = {"real": episode.arrays, "free": twin_arrays(episode.arrays, policy.log)}
        for part in PARTS:
            manifest = manifests[part]
            if eid in manifest.ids():
                continue  # written before an interruption
            rel = f"episodes/{eid}.safetensors"
            meta = {**episode.meta, "id": eid, "collection": manifest.config_hash}
            sha = dataset.write_episode(dirs[part] / rel, arrays[part], meta)
            manifest.episodes.append({"id": eid, "file": rel, "track": route.track, "route": route.id,
                                      "seed": offset, "traffic_seed": result.traffic_seed,
                                      "steps": int(episode.steps), "sha256": sha, "ds": result.ds,
                                      "termination": result.termination})
            dataset.write_manifest(manifest)


def source_hash(weights: Path) -> str:
    meta = json.loads((weights / "proxy" / "all-token.json").read_text())
    return str(meta["config_hash"])


def arm_path(out: Path, arm: str) -> Path:
    return out / f"arm-{arm}.safetensors"


def held_in(episodes: list, every: int) -> list:
    """The episodes `fit` trains on: all but every `every`-th (`pairs --offset 0` reads those)."""
    return [ep for i, ep in enumerate(episodes) if i % every]


def build_samples(model: DrivingMLLM, profile, recipe: Recipe, dirs: list[Path],
                  hold_out_every: int | None = None) -> tuple[FeatureBank, SampleSet]:
    episodes = load_all(dirs)
    if hold_out_every is not None:
        episodes = held_in(episodes, hold_out_every)
        if not episodes:
            raise SystemExit(f"{dirs}: no episode is left after holding out every {hold_out_every}-th")
    store = FrameStore.from_episodes(episodes)
    bank = encode_store(model.encoder, store, progress=True)
    samples = SampleSet.build(store, profile.frames, profile.frame_stride, recipe.data.sample_stride,
                              model.tokenizer, profile.text_tokens)
    return bank, samples


def train(args: argparse.Namespace) -> None:
    from tokenbench.train.all_token import train_all_token

    path = arm_path(args.out, args.arm)
    if path.exists():
        print(f"{path} is trained already (a finished arm is never retrained)")
        return
    recipe, profile = recipe_and_profile(args.profile)
    want = recipe.dagger.episodes * len(recipe.data.tracks)
    for part in PARTS:
        have = sum(len(dataset.read_manifest(d).episodes) for d in data_dirs(args.out, part))
        if have != want:
            raise SystemExit(f"{args.out}: {have} {part} episodes, expected {want}: finish `collect` first")
    torch.set_num_threads(args.threads)
    model = load_mllm(profile, "all", weights=args.weights)
    hold_out = args.every if args.arm == "fit" else None
    bank, samples = build_samples(model, profile, recipe, data_dirs(args.out, "real"), hold_out)
    if args.arm in ("twins", "fit"):
        free_bank, free_samples = build_samples(model, profile, recipe, data_dirs(args.out, "free"), hold_out)
        samples = SampleSet.concat(samples, free_samples, len(bank))
        bank = FeatureBank.concat(bank, free_bank)
    optim = replace(recipe.dagger.optim, steps=args.steps)
    start = time.perf_counter()
    fit = train_all_token(model, bank, samples, recipe, True, optim=optim, desc=f"twins pilot: {args.arm}",
                          weights=sample_weights(samples.kinds, recipe.balance))
    tensors = {**prefixed(model.projector, "projector"), **prefixed(model.head, "head"),
               **prefixed(model.llm, "llm")}
    meta = {"arm": args.arm, "steps": str(args.steps), "samples": str(len(samples)),
            "source_all_token": source_hash(args.weights), "seconds": f"{time.perf_counter() - start:.0f}",
            **({"held_out_every": str(args.every)} if hold_out else {})}
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().clone() for k, v in tensors.items()}, tmp, metadata=meta)
    atomic_write_bytes(path.with_suffix(".json"), (json.dumps({**meta, "fit": fit.to_dict()}, indent=1)
                                                   + "\n").encode())
    print(f"{args.arm}: {len(samples)} samples, {args.steps} steps, {meta['seconds']} s -> {path}")


def load_arm(args: argparse.Namespace) -> DrivingMLLM:
    path = arm_path(args.out, args.arm)
    if not path.is_file():
        raise SystemExit(f"{path} is missing: run `train --arm {args.arm}` first")
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    if meta.get("source_all_token") != source_hash(args.weights):
        raise SystemExit(f"{path} was trained from another all-token model "
                         f"({meta.get('source_all_token')}), not {args.weights}'s")
    _, profile = recipe_and_profile(args.profile)
    model = load_mllm(profile, "all", weights=args.weights)
    tensors = load_file(str(path))
    for name in ("projector", "head", "llm"):
        load_prefixed(getattr(model, name), tensors, name, path)
    return as_shipped(model).eval()  # as the shipped weights are stored


def routes(args: argparse.Namespace) -> list[str] | None:
    return args.routes.split(",") if args.routes else None


def drive(args: argparse.Namespace) -> None:
    from tokenbench.agent import ModelPolicy
    from tokenbench.sim.evaluate import evaluate

    torch.set_num_threads(1)
    policy = ModelPolicy(load_arm(args), seed=0, name=f"all[twins-pilot {args.arm}]")
    _, summary = evaluate(args.track, policy, runs=args.runs, results_path=args.json, route_ids=routes(args),
                          agent_config={"pilot": "vehicle_twins", "arm": args.arm, "out": str(args.out)})
    ds = summary["ds"]
    print(f"{policy.name} {args.track}: DS {ds['mean']:.1f} ± {ds['std']:.1f}  "
          f"RC {summary['rc']['mean']:.1f}  IS {summary['is']['mean']:.2f}")


def probe(args: argparse.Namespace) -> None:
    from tokenbench.agent import ModelPolicy

    torch.set_num_threads(1)
    model = load_arm(args)
    name = f"all[twins-pilot {args.arm}]"
    probe_script = Path(__file__).with_name("probe_vehicle_response.py")  # the scripts are no package
    spec = importlib.util.spec_from_file_location("probe_vehicle_response", probe_script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    copies = (ModelPolicy(model, seed=0, name=name), ModelPolicy(model, seed=0, name=name))
    config = {"pilot": "vehicle_twins", "arm": args.arm, "out": str(args.out), "reducer": "all",
              "budget": None, "profile": args.profile, "track": args.track, "seed": args.seed,
              "policy_seed": 0}
    module.drive_probe(*copies, args.track, routes(args), args.seed, args.json, config)


@torch.inference_mode()
def plan_speeds(model: DrivingMLLM, bank: FeatureBank, samples: SampleSet, batch: int = 32) -> torch.Tensor:
    """The model's planned speed (last waypoint's forward distance / 2.5 s) for every sample [S]."""
    out = []
    for s in range(0, len(samples), batch):
        idx = torch.arange(s, min(s + batch, len(samples)))
        wp = model.forward_tokens(bank.window(samples.frame_index[idx]), samples.text_ids[idx],
                                  samples.text_mask[idx])
        out.append(wp[:, -1, 0] / HORIZON_S)
    return torch.cat(out)


def pairs(args: argparse.Namespace) -> None:
    """Open loop on the twin pairs of every `--every`-th collected episode from `--offset` (with offset 0:
    training data of `control` and `twins`, held out from `fit`; any other offset: training data of all):
    where the labels say the traffic slows the expert by >= 2 m/s, how much does the model's plan on the
    real frames lie below its plan on the vehicle-free twin? share = model / label difference; pair_r2:
    the R^2 of the model's difference against the labels' over every pair (added in session 22)."""
    torch.set_num_threads(args.threads)
    if args.arm == "shipped":
        _, profile = recipe_and_profile(args.profile)
        model = load_mllm(profile, "all", weights=args.weights).eval()
    else:
        model = load_arm(args)
    row = {"arm": args.arm, **pairs_row(model, args.out, args.profile, args.every, args.offset)}
    print(json.dumps(row))


def pairs_row(model: DrivingMLLM, out: Path, profile_name: str, every: int, offset: int) -> dict:
    """`pairs`' measures of one all-token model on the twin pairs of every `every`-th episode of the
    collection in `out` from `offset` (also what scripts/pilot_refit_last_round.py `pairs` reports)."""
    recipe, profile = recipe_and_profile(profile_name)
    speeds, labels = {}, {}
    for part in PARTS:
        dirs = data_dirs(out, part)
        episodes = load_all(dirs)[offset::every]
        if not episodes:
            raise SystemExit(f"{dirs}: no episode at --offset {offset} --every {every}")
        store = FrameStore.from_episodes(episodes)
        bank = encode_store(model.encoder, store)
        samples = SampleSet.build(store, profile.frames, profile.frame_stride, recipe.data.sample_stride,
                                  model.tokenizer, profile.text_tokens)
        speeds[part] = plan_speeds(model, bank, samples)
        labels[part] = samples.target[:, -1, 0] / HORIZON_S
    label_resp = labels["free"] - labels["real"]
    model_resp = speeds["free"] - speeds["real"]
    slows = label_resp >= 2.0
    share = float(model_resp[slows].mean() / label_resp[slows].mean()) if slows.any() else float("nan")
    sst = float(((label_resp - label_resp.mean()) ** 2).sum())  # pair R^2 as probe_vehicle_tokens scores it
    pair_r2 = 1.0 - float(((model_resp - label_resp) ** 2).sum()) / sst if sst > 0 else float("nan")
    means = {f"{who}_{part}": round(float(values[part][slows].mean()), 3)
             for who, values in (("label", labels), ("model", speeds)) for part in PARTS}
    row = {"every": every, "offset": offset, "pairs": len(label_resp), "slows": int(slows.sum()), **means,
           "share": round(share, 3), "pair_r2": round(pair_r2, 3)}
    return {k: (None if isinstance(v, float) and v != v else v) for k, v in row.items()}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", choices=("collect", "train", "drive", "probe", "pairs"))
    ap.add_argument("--out", type=Path, required=True, help="the pilot's folder (data and arms)")
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, default=PACKAGED_WEIGHTS / "default",
                    help="the source weights (default: the shipped ones)")
    ap.add_argument("--shard", type=int, default=0)
    ap.add_argument("--shards", type=int, default=1)
    ap.add_argument("--arm", choices=(*ARMS, "shipped"), default=None,
                    help="an arm; pairs also takes 'shipped' (the source model itself)")
    ap.add_argument("--every", type=int, default=8,
                    help="pairs: every k-th collected episode; train --arm fit: holds those out")
    ap.add_argument("--offset", type=int, default=0, help="pairs: the first of those episodes")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--track", default="long")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--routes", default=None, help="drive / probe: comma-separated route ids (default: all)")
    ap.add_argument("--seed", type=int, default=1, help="probe: the traffic seed offset")
    ap.add_argument("--json", type=Path, default=None, help="drive / probe: resumable record")
    args = ap.parse_args(argv)
    if not 0 <= args.shard < args.shards:
        raise SystemExit(f"--shard {args.shard} must lie in [0, --shards {args.shards})")
    if args.command != "collect" and args.arm is None:
        raise SystemExit(f"{args.command} needs --arm ({' or '.join(ARMS)})")
    if args.arm == "shipped" and args.command != "pairs":
        raise SystemExit("--arm shipped is for pairs only (its drives: reports/default-tracks)")
    if args.every < 1 or not 0 <= args.offset < args.every:
        raise SystemExit(f"--every {args.every} / --offset {args.offset}: "
                         "need every >= 1 and 0 <= offset < every")
    if args.command == "train" and args.arm == "fit" and args.every < 2:
        raise SystemExit("train --arm fit holds out every --every-th episode: --every must be >= 2")
    if args.command == "probe" and args.json is None:
        raise SystemExit("probe needs --json")
    {"collect": collect, "train": train, "drive": drive, "probe": probe, "pairs": pairs}[args.command](args)


if __name__ == "__main__":
    main()
