"""Language instructions in LangAuto's spirit: the bank, the navigator, misleading commands, notices.

The bank (`routes/instructions.toml`, versioned) has navigation classes (follow the lane / road,
change lane left / right, turn left / right / go straight at the intersection, take the n-th
roundabout exit, take the highway exit, merge) and notice classes (a car braking ahead, a car merging
from the right), each with >= 5 paraphrases; "{distance}" is filled with the metres to the maneuver,
rounded to 10 m (10..500).

`Navigator` decides the text shown at every policy step, as LMDrive's agent does on LangAuto:
- the route's instruction events fire when the ego's route progress passes their `at_m`; each new
  instruction gets a paraphrase drawn from a seeded RNG;
- whenever the instruction changes, with probability 0.2 a *misleading* instruction is shown instead
  for 20 policy steps (~2 s), then the true one (LMDrive `lmdriver_agent.py`; landscape §B.2).
  Misleading commands are navigation commands that are infeasible where the ego is: a lane change
  towards a side with no lane, a turn away from any intersection, a roundabout exit outside a
  roundabout, a highway exit or merge where the route has none. A good agent ignores them;
- notices (LangAuto-Notice) are appended to the current text for 20 steps when their event occurs
  (`notices.py`), at most once per 50 steps;
- a lane change is kept until it is done (navigator version 2): on a freeway, while the route says
  "follow the lane / road" but the ego's centre is more than half a lane (2 m) off the route's lane,
  the navigator tells it to change lanes towards that lane (keeping the text of the lane change it
  missed, if that was the last instruction), until the ego is back within 1 m of the lane centre.
  Only where the road has a lane on the ego's side of the route lane (not on a ramp or an exit).
  Why: the route's events fire with route progress, so an ego that had not finished a lane change
  (the expert waiting for a gap, or a learner that missed it) was told "follow the lane" while the
  only right answer was still the lane change; in DAgger data (a learner drives, the expert labels)
  44 % of the "follow the lane" labels on highway routes went more than 2 m to the left
  (scripts/text_label_agreement.py). A car's navigation system, too, repeats "keep left" until you do.
The RNG is seeded from the episode's traffic seed, so an episode's texts are deterministic.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

BANK_FILE = Path(__file__).parent / "routes" / "instructions.toml"
BANK_VERSION = 1
# What the navigator shows, versioned: part of every collection's config and of the training data's hash,
# so episodes (and weights) from another navigator are never mixed in. 2: lane changes kept until done.
NAVIGATOR_VERSION = 2
DISTANCES = tuple(range(10, 501, 10))
MISLEADING_PROBABILITY = 0.2
MISLEADING_STEPS = 20
NOTICE_STEPS = 20
NOTICE_COOLDOWN_STEPS = 50
PLACES = ("any", "freeway", "intersection", "roundabout")
MANEUVERS = ("junction", "exit", "merge")
LANE_KEEPING = ("follow_lane", "follow_road")
OFF_LANE_M = 2.0  # the ego's centre is in another lane than the route's: half a 4-m lane
BACK_IN_LANE_M = 1.0  # the lane change is done: within 1 m of the route lane's centre


class InstructionBankError(ValueError):
    """The instruction bank file is malformed; the message names the file."""


@dataclass(frozen=True)
class InstructionClass:
    name: str
    group: str  # "navigation" | "notice"
    place: str
    maneuver: str | None
    texts: tuple[str, ...]


def _parse_bank(path: Path) -> dict[str, InstructionClass]:
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise InstructionBankError(f"{path}: cannot read the instruction bank ({err})") from err
    if data.get("format_version") != BANK_VERSION:
        raise InstructionBankError(f"{path}: format_version must be {BANK_VERSION}")
    classes = {}
    for name, spec in dict(data.get("classes", {})).items():
        group, place = spec.get("group"), spec.get("place", "any")
        maneuver, texts = spec.get("maneuver"), spec.get("texts", [])
        if group not in ("navigation", "notice"):
            raise InstructionBankError(f"{path}: class {name!r}: group must be navigation or notice")
        if place not in PLACES:
            raise InstructionBankError(f"{path}: class {name!r}: place must be one of {PLACES}")
        if maneuver is not None and maneuver not in MANEUVERS:
            raise InstructionBankError(f"{path}: class {name!r}: maneuver must be one of {MANEUVERS}")
        if len(texts) < 4 or not all(isinstance(t, str) and t.strip() for t in texts):
            raise InstructionBankError(f"{path}: class {name!r} needs at least 4 non-empty paraphrases")
        for t in texts:
            if "{distance}" in t and maneuver is None:
                raise InstructionBankError(f"{path}: class {name!r} uses {{distance}} but has no maneuver")
        classes[name] = InstructionClass(name, group, place, maneuver, tuple(texts))
    if not classes:
        raise InstructionBankError(f"{path}: no instruction classes")
    return classes


@lru_cache(maxsize=4)
def load_bank(path: str = str(BANK_FILE)) -> dict[str, InstructionClass]:
    return _parse_bank(Path(path))


def navigation_kinds() -> tuple[str, ...]:
    return tuple(k for k, c in load_bank().items() if c.group == "navigation")


def notice_kinds() -> tuple[str, ...]:
    return tuple(k for k, c in load_bank().items() if c.group == "notice")


def round_distance(metres: float) -> int:
    return int(np.clip(10 * round(float(metres) / 10.0), DISTANCES[0], DISTANCES[-1]))


def fill(text: str, distance_m: float | None) -> str:
    if "{distance}" not in text:
        return text
    return text.replace("{distance}", str(round_distance(distance_m if distance_m is not None else 100.0)))


def all_instruction_texts() -> list[str]:
    """Every text the navigator can show, placeholders filled with every distance (sorted, unique).

    A notice is shown appended to the navigation text ("<navigation> <notice>"); both parts are here.
    This is the corpus for the model's SentencePiece tokenizer.
    """
    texts = set()
    for c in load_bank().values():
        for t in c.texts:
            texts.update(fill(t, d) for d in DISTANCES) if "{distance}" in t else texts.add(t)
    return sorted(texts)


@dataclass(frozen=True)
class Shown:
    """What the navigator shows at one step."""

    text: str
    kind: str  # the navigation class shown (the misleading one while it is shown)
    misleading: bool
    notice: str | None
    correction: bool = False  # a lane change back to the route's lane the route's events did not give


class Navigator:
    """Which instruction text the ego sees at each policy step of one route."""

    def __init__(self, events, plan, rng: np.random.Generator, *,
                 misleading_probability: float = MISLEADING_PROBABILITY):
        bank = load_bank()
        unknown = sorted({e.kind for e in events} - set(bank))
        if unknown:
            raise ValueError(f"unknown instruction classes {unknown}")
        self.bank = bank
        self.events = sorted(events, key=lambda e: e.at_m)
        self.plan = plan
        self.rng = rng
        self.p_mislead = float(misleading_probability)
        self._next = 0
        self._true: tuple[str, str] | None = None  # (kind, text)
        self._mislead: tuple[str, str] | None = None
        self._mislead_until = -1
        self._notice: str | None = None
        self._notice_kind: str | None = None
        self._notice_until = -1
        self._notice_ready = 0
        self._correction: tuple[str, str] | None = None

    def _text(self, kind: str, s: float) -> str:
        c = self.bank[kind]
        text = c.texts[int(self.rng.integers(len(c.texts)))]
        distance = None
        if c.maneuver is not None:
            target = self.plan.maneuvers.get(c.maneuver)
            distance = (target - s) if target is not None else float(self.rng.choice(DISTANCES[4:30]))
        return fill(text, distance)

    def infeasible(self, kind: str, s: float) -> bool:
        """Whether a navigation command cannot be carried out at route position s."""
        c = self.bank[kind]
        plan = self.plan
        i = plan.path.index_at(s)
        if c.place not in ("any", plan.place):
            return True
        if kind == "change_lane_left":
            return int(plan.path.lanes_left[i]) == 0
        if kind == "change_lane_right":
            return int(plan.path.lanes_right[i]) == 0
        if c.maneuver in ("exit", "merge"):
            at = plan.maneuvers.get(c.maneuver)
            return at is None or s > at + 50.0
        return False

    def _lane_correction(self, s: float, lateral: float, previous: tuple[str, str] | None
                         ) -> tuple[str, str] | None:
        """The lane change that takes the ego back to the route's lane, if it needs one (see the module
        docstring); `lateral` is the ego's right-positive offset from the route path."""
        if self.plan.place != "freeway" or self._true is None or self._true[0] not in LANE_KEEPING:
            return None
        if abs(lateral) <= (BACK_IN_LANE_M if self._correction is not None else OFF_LANE_M):
            return None
        i = self.plan.path.index_at(s)
        lanes_beside = self.plan.path.lanes_right[i] if lateral > 0 else self.plan.path.lanes_left[i]
        if int(lanes_beside) == 0:
            return None  # beside the route lane there is no lane: off the road, not in another lane
        kind = "change_lane_left" if lateral > 0 else "change_lane_right"
        if previous is not None and previous[0] == kind:
            return previous  # the lane change the ego has not finished: keep its words
        return kind, self._text(kind, s)

    def update(self, s: float, step: int, notice_kind: str | None = None, lateral: float = 0.0) -> Shown:
        """The text at route progress `s` (m) and policy step `step`; `notice_kind` is the notice event
        detected now, if any; `lateral` the ego's offset from the route path (m, right-positive)."""
        previous = self._correction or self._true  # what the ego was told to do so far
        while self._next < len(self.events) and s >= self.events[self._next].at_m:
            kind = self.events[self._next].kind
            self._true = (kind, self._text(kind, s))
            self._next += 1
        self._correction = self._lane_correction(s, lateral, previous)
        # a misleading command may replace any new instruction: a route event's or a lane correction's
        # (an event hidden by a lane change kept is no change)
        if (self._correction or self._true) != previous:
            roll = float(self.rng.uniform())
            if roll < self.p_mislead:
                candidates = [k for k, c in self.bank.items()
                              if c.group == "navigation" and self.infeasible(k, s)]
                if candidates:
                    kind = candidates[int(self.rng.integers(len(candidates)))]
                    self._mislead = (kind, self._text(kind, s))
                    self._mislead_until = step + MISLEADING_STEPS
        if self._true is None:
            raise ValueError("the route has no instruction at 0 m")
        if notice_kind is not None and step >= self._notice_ready:
            self._notice_kind = notice_kind
            self._notice = self._text(notice_kind, s)
            self._notice_until = step + NOTICE_STEPS
            self._notice_ready = step + NOTICE_STEPS + NOTICE_COOLDOWN_STEPS
        misleading = step < self._mislead_until
        kind, text = self._mislead if misleading else (self._correction or self._true)
        notice = self._notice if step < self._notice_until else None
        return Shown(text=f"{text} {notice}" if notice else text, kind=kind, misleading=misleading,
                     notice=self._notice_kind if notice else None,
                     correction=self._correction is not None and not misleading)
