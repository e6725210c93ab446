"""When and at what resolution the mapper trains: keeping up live on a CPU (§III-B, issue 10).

The paper trains its map beside the tracker on a GPU; on a CPU the mapper has to ration
its time, or it falls ever further behind the tracker and leaves a long tail after the
last frame. Two pure policies, kept apart from the mapper so they can be tested alone,
and the one rule (`KeyframeTraining`) by which the plain pipeline and the mapper node
both decide how much to train (DESIGN §1, "one owner per job"):

- `TrainBudget`: every keyframe grants `per_keyframe_s` seconds of training (the trainer's
  CPU time, `Mapper._one_step`).
  Time not yet spent is owed; what is owed never exceeds `max_lag_keyframes` keyframes'
  worth: the excess is dropped (and counted), so the mapper is never more than that many
  keyframes behind and the tail after the last keyframe is at most
  `max_lag_keyframes * per_keyframe_s`. A pose correction that moves keyframes (a loop,
  global BA) grants each moved keyframe's worth again, within the same cap: the map
  moved with its keyframes (`Mapper.update_poses`) but was fitted to the old poses.
- `pyramid_level`: a view is trained coarse to fine. Its first iterations run at the
  coarsest level of its image pyramid (cheap, and what a new view's Gaussians need first:
  position, colour and coverage); after `warmup` iterations per level it reaches the
  finest level, which then takes only the share `fine_share` of its iterations, the
  others a level above: a full-resolution step costs four times a half-resolution one
  and pays only for detail the half-resolution steps have left.
- `KeyframeTraining`: what a keyframe owes, in seconds (`keyframe_budget_s` > 0: the
  mapper's `TrainBudget` keeps the account) or in iterations (`iterations_per_keyframe`
  each, counted here), and the training that pays it, in chunks or all at once.
"""
from __future__ import annotations

import math
import time

import numpy as np


class TrainBudget:
    """Owed training seconds: granted per keyframe, spent by training, capped (bounded lag).

    Times are passed in (seconds), so the policy is deterministic and testable.
    """

    def __init__(self, per_keyframe_s: float, max_lag_keyframes: float):
        if per_keyframe_s < 0 or max_lag_keyframes <= 0:
            raise ValueError(f'per_keyframe_s must be >= 0 and max_lag_keyframes > 0, got '
                             f'{per_keyframe_s} and {max_lag_keyframes}')
        self.per_keyframe_s = float(per_keyframe_s)
        self.max_lag_keyframes = float(max_lag_keyframes)
        self.owed_s = 0.0       # training seconds still owed
        self.granted_s = 0.0    # granted in total (after the cap)
        self.spent_s = 0.0      # spent in total (owed or not)
        self.dropped_s = 0.0    # grants dropped by the cap
        self.keyframes = 0

    @property
    def cap_s(self) -> float:
        """Return the most that can be owed: max_lag_keyframes keyframes' worth."""
        return self.max_lag_keyframes * self.per_keyframe_s

    def add_keyframe(self) -> None:
        """Grant one keyframe's training time (what exceeds the cap is dropped)."""
        self.keyframes += 1
        self.grant(1.0)

    def grant(self, keyframes: float) -> None:
        """Grant `keyframes` keyframes' worth of training, within the cap (a pose
        correction re-owes the training of the keyframes it moved)."""
        owed = self.owed_s + max(0.0, float(keyframes)) * self.per_keyframe_s
        self.dropped_s += max(0.0, owed - self.cap_s)
        new = min(owed, self.cap_s)
        self.granted_s += new - self.owed_s
        self.owed_s = new

    def spend(self, seconds: float) -> None:
        """Book `seconds` of training (training beyond what is owed is free time)."""
        seconds = max(0.0, float(seconds))
        self.spent_s += seconds
        self.owed_s = max(0.0, self.owed_s - seconds)

    def lag_keyframes(self) -> float:
        """Return how many keyframes' worth of training is owed."""
        return self.owed_s / self.per_keyframe_s if self.per_keyframe_s > 0 else 0.0

    def done(self) -> bool:
        """Return True when nothing is owed."""
        return self.owed_s <= 0.0

    def stats(self) -> dict:
        """Return the budget's counters (seconds) for the mapper's stats."""
        return {'budget_left_s': self.owed_s, 'budget_granted_s': self.granted_s,
                'budget_spent_s': self.spent_s, 'budget_dropped_s': self.dropped_s,
                'lag_keyframes': self.lag_keyframes()}


def pyramid_level(view_iterations: int, levels: int, warmup: int, fine_share: float,
                  rng: np.random.Generator) -> int:
    """Return the pyramid level (0 = finest) of a view's next training iteration.

    Args:
        view_iterations: iterations this view has been trained so far.
        levels: pyramid levels (1: no pyramid).
        warmup: iterations per level before the next finer one starts.
        fine_share: after the warm-up, the share of iterations at level 0 (the rest at 1).
        rng: random generator (the finest-level draw).
    """
    if levels <= 1:
        return 0
    coarse = levels - 1 - int(view_iterations) // max(1, int(warmup))
    if coarse > 0:
        return coarse
    return 0 if rng.random() < fine_share else 1


def pyramid_scales(finest_scale: float, levels: int) -> list[float]:
    """Return the image scale of each level, finest first (halved per level)."""
    return [float(finest_scale) / 2 ** k for k in range(max(1, int(levels)))]


# How long a node's `Mapper.train_for` call runs before the node looks at its inputs
# (new keyframes, pose corrections, save requests) again.
CHUNK_S = 0.25


class KeyframeTraining:
    """The mapper's training budget: what its keyframes owe and the training that pays it.

    One rule for both paths: `pipeline.plain` pays each keyframe's debt at once, the
    mapper node in chunks between its inputs, and `pipeline.ros` waits for the total
    `iterations_for(keyframes)`. On the time budget (`keyframe_budget_s` > 0) the
    mapper's own `TrainBudget` holds the account (keyframes and pose corrections grant,
    training spends); otherwise each keyframe owes `iterations_per_keyframe` iterations,
    counted here. The mapper is passed in (any object with `train`, `train_for` and
    `budget_done`, as `Mapper`), so the rule is testable without one.

    Args:
        config: the MapperConfig (`keyframe_budget_s`, `iterations_per_keyframe`).
    """

    def __init__(self, config):
        self.timed = config.keyframe_budget_s > 0
        self.per_keyframe = 0 if self.timed else int(config.iterations_per_keyframe)
        self.owed_iterations = 0     # iteration budget only
        self.iterations = 0          # trained in total
        self.train_s = 0.0           # wall clock spent training

    def iterations_for(self, keyframes: int) -> int:
        """Return the iterations `keyframes` keyframes owe in all (0 on the time budget)."""
        return self.per_keyframe * int(keyframes)

    def keyframe_added(self) -> None:
        """Book a new keyframe's debt (on the time budget the mapper books it)."""
        self.owed_iterations += self.per_keyframe

    def owed(self, mapper) -> int:
        """Return the iterations owed, or 1 / 0 on the time budget (queued keyframes
        and pose corrections count as owed)."""
        if self.timed:
            return 0 if mapper.budget_done() else 1
        return self.owed_iterations

    def train(self, mapper, chunk: int | None = None, max_s: float = math.inf,
              idle: bool = False) -> int:
        """Train what is owed, at most `chunk` iterations or `max_s` seconds; return the
        iterations run.

        With `idle`, train on beyond the debt (free time: a whole `chunk` of iterations,
        or the whole `max_s`). The debt is booked before training: a step that fails is
        not retried forever.
        """
        t0 = time.perf_counter()
        if self.timed:
            n = mapper.train_for(max_s, idle=idle)
        else:
            owed = self.owed_iterations
            if owed > 0:
                n = owed if chunk is None else min(int(chunk), owed)
            else:
                n = int(chunk) if idle and chunk is not None else 0
            if n <= 0:
                return 0
            self.owed_iterations = max(0, owed - n)
            mapper.train(n)
        self.train_s += time.perf_counter() - t0
        self.iterations += n
        return n
