"""One registry from a policy's command-line name to the policy: `scope detect`, `scope eval`
and config files all go through `make_policy`.

A name is `NAME` or `NAME:ARG` ("round-robin:4", "scopenet:0.7"). Eval-only baselines (the
oracle and random) need the ground truth and are refused by `scope detect`. A budget
(`--budget B`, detector calls a frame) holds a learned policy, round-robin without an
interval and the oracle to B through their floor (`floor.Floor`); a schedule whose cost is
fixed refuses one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from scopecli.core.defaults import DETECTOR_INPUT
from scopecli.core.errors import ScopeError
from scopecli.policies.base import Policy
from scopecli.policies.baselines import OraclePolicy, RandomPolicy
from scopecli.policies.floor import DEFAULT_BUDGET, SHORT_TURN, Floor
from scopecli.policies.schedules import FullFrame, LeastRecent, RoundRobin, Tiles


@dataclass(frozen=True)
class Spec:
    """A policy's name as given, split at its first colon."""

    text: str
    name: str
    arg: str | None

    @classmethod
    def parse(cls, text: str) -> Spec:
        name, _, arg = text.partition(":")
        return cls(text, name, arg or None)

    @property
    def learned(self) -> bool:
        return self.name in LEARNED

    def no_arg(self) -> None:
        if self.arg is not None:
            raise ScopeError(f"policy {self.text!r} takes no argument; choose one of {', '.join(POLICY_NAMES)}")

    def every(self, default: int | None) -> int:
        """The frame interval of `interval:N` and `round-robin[:N]`."""
        if self.arg is None:
            if default is None:
                raise ScopeError(f"policy {self.text!r} needs a frame interval, e.g. {self.text}:5")
            return default
        if not self.arg.isdigit() or int(self.arg) < 1:
            raise ScopeError(f"policy {self.text!r}: the interval must be a positive integer")
        return int(self.arg)

    def number(self, what: str, example: str, ok: Callable[[float], bool], kind: str) -> float:
        """The argument as a number that passes `ok`; else one line saying it must be `kind`."""
        try:
            value = float(self.arg)
        except ValueError:
            value = float("nan")  # refused below, as out of range is
        if not ok(value):
            raise ScopeError(f"policy {self.text!r}: {what} must be {kind}, e.g. {example}")
        return value

    def probability(self, what: str, example: str) -> float:
        return self.number(what, example, lambda v: 0 < v < 1, "a probability between 0 and 1")


@dataclass(frozen=True)
class Options:
    """What building a policy may need besides its name."""

    model: str | Path | None = None  # a ScopeNet ONNX model (None: the shipped one)
    providers: list[str] | None = None  # onnxruntime execution providers
    max_look_gap: int | None = None  # the floor's look gap in frames (None: LOOK_EVERY per tile; 0: no floor)
    tile: tuple[int, int] = DETECTOR_INPUT  # the detector's tile (`OnnxDetector.tile`): what the grid is sized by
    threads: int = 0  # the policy's onnxruntime threads (0: scopenet.POLICY_THREADS)
    budget: float | None = None  # detector calls a frame (None: scout's default, the others none)
    view: object = None  # eval only: the ground truth's view of what is tracked (the oracle's)
    reference_ratio: float = 0.25  # eval only: the key-frame ratio of `random` without one


def _floored(learned: Policy, o: Options) -> Policy:
    """A learned policy on its floor, under the budget if there is one; gap 0 and no budget:
    the policy alone. With the default gap, round-robin stands in for it where the budget's
    turn is short (`floor.SHORT_TURN`); a gap given runs the policy there too."""
    if o.max_look_gap == 0 and o.budget is None:
        return learned
    return Floor(learned, o.max_look_gap, o.tile, o.budget, SHORT_TURN if o.max_look_gap is None else 0)


def _scopenet(spec: Spec, o: Options) -> Policy:
    from scopecli.policies.scopenet import SKIP_THRESHOLD, ScopeNetPolicy, shipped_policy

    model = o.model or shipped_policy()
    if model is None:
        raise ScopeError("policy 'scopenet' needs a model: pass --policy-model policy.onnx (none ships with this installation)")
    threshold = spec.probability("the skip threshold", "scopenet:0.7") if spec.arg else SKIP_THRESHOLD
    return _floored(ScopeNetPolicy(model, o.providers, threshold, o.threads), o)


def _scout(spec: Spec, o: Options) -> Policy:
    from scopecli.policies.scout import ScoutPolicy, shipped_scout

    model = o.model or shipped_scout()
    if model is None:
        raise ScopeError("policy 'scout' needs a model: pass --policy-model scout.json (none ships with this installation)")
    threshold = spec.number("the look threshold (untracked vehicles)", "scout:2", lambda v: v > 0,
                            "a positive number") if spec.arg else None
    return _floored(ScoutPolicy(model, threshold), replace(o, budget=o.budget or DEFAULT_BUDGET))


def _round_robin(spec: Spec, o: Options) -> Policy:
    """`round-robin:N` a key-frame every N frames; `round-robin` under a budget, as often as it
    allows (every 1 / budget frames: the tile seen least recently, on every call the account
    holds); else every frame."""
    if o.budget is not None and spec.arg is None:
        return Floor(LeastRecent(), 0, o.tile, o.budget)
    return RoundRobin(every=spec.every(1))


def _fixed(make: Callable[[], Policy]) -> Callable[[Spec, Options], Policy]:
    def build(spec: Spec, o: Options) -> Policy:
        spec.no_arg()
        return make()
    return build


@dataclass(frozen=True)
class Entry:
    usage: str  # the name as the help lists it
    build: Callable[[Spec, Options], Policy]
    eval_only: bool = False
    budgeted: bool = False  # takes a budget


POLICIES: dict[str, Entry] = {
    "scout": Entry("scout[:T]", _scout, budgeted=True),
    "scopenet": Entry("scopenet[:P]", _scopenet, budgeted=True),
    "full-frame": Entry("full-frame", _fixed(FullFrame)),
    "tiles": Entry("tiles", _fixed(Tiles)),
    "tiles+full": Entry("tiles+full", _fixed(lambda: Tiles(with_full_frame=True))),
    "interval": Entry("interval:N", lambda spec, o: Tiles(every=spec.every(None))),
    "round-robin": Entry("round-robin[:N]", _round_robin, budgeted=True),
    "oracle": Entry("oracle", lambda spec, o: OraclePolicy(o.view) if o.budget is None else
                    Floor(OraclePolicy(o.view), 0, o.tile, o.budget), eval_only=True, budgeted=True),
    "random": Entry("random[:RATIO]", lambda spec, o: RandomPolicy(
        spec.probability("the key-frame ratio", "random:0.25") if spec.arg else o.reference_ratio), eval_only=True),
}
LEARNED = {"scopenet", "scout"}
POLICY_NAMES = tuple(e.usage for e in POLICIES.values() if not e.eval_only)


def make_policy(spec: str, model: str | Path | None = None, providers: list[str] | None = None,
                max_look_gap: int | None = None, tile: tuple[int, int] = DETECTOR_INPUT, threads: int = 0,
                budget: float | None = None, **eval_only: object) -> Policy:
    """Build a policy from its command-line name (see POLICY_NAMES); a learned one stands on
    a `Floor` with this look gap in frames (None: the default; 0: no forced looks, and without
    a budget the learned policy alone), under `budget` detector calls a frame (None: scout's
    `DEFAULT_BUDGET`, none for the others), with its onnxruntime `threads` (0:
    `scopenet.POLICY_THREADS`). The eval-only baselines are built only when their `view`
    (oracle) or `reference_ratio` (random) is passed."""
    parsed = Spec.parse(spec)
    entry = POLICIES.get(parsed.name)
    if entry is None or (entry.eval_only and not eval_only):
        raise ScopeError(f"unknown policy {spec!r}; choose one of {', '.join(POLICY_NAMES)}")
    if budget is not None:
        if not 0 < budget <= 1:
            raise ScopeError(f"--budget {budget:g}: detector calls a frame must be above 0 and at most 1 (a tile a "
                             "frame), e.g. 0.1; for more, --policy interval:N or tiles")
        if not entry.budgeted or (parsed.name == "round-robin" and parsed.arg is not None):
            raise ScopeError(f"--budget: policy {spec!r} has a fixed cost; a budget holds "
                             f"{', '.join(k for k, e in POLICIES.items() if e.budgeted and not e.eval_only)} "
                             "(round-robin without an interval)")
    return entry.build(parsed, Options(model, providers, max_look_gap, tile, threads, budget, **eval_only))
