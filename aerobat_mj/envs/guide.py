"""Guided starts: training episodes whose first steps another policy flies (a jump-start curriculum).

``PerchVectorEnv(..., guide=GuidedStarts(policy, steps))``: when a member starts an episode, the
*guide* policy flies its first h control steps (h = ``steps(rng)``, drawn per episode), and the
learner receives the episode from step h on: its first observation is the one at step h, and its
rewards, return and length count from there.  Success is still judged on the whole episode (the
criterion's tracker runs through the guide's steps), so a learner that takes over after the roll has
to keep the hold.  Everything else is the env's: the guide's actions go through the same
:meth:`~aerobat_mj.envs.engine.PerchEngine.step`, the observations it sees are the env's (the member's
own sensor-noise stream), and the learner's first observation is the observation a plain env gives
after those h steps of the guide, bit for bit (tests/test_envs.py).

Why (docs/LEARNING.md §4): a learner that never completes the hold in training never sees the
hold's rewards.  With the guide flying the early steps the learner starts where the guide is, late in
the manoeuvre at first; moving h towards 0 over training (the curriculum of Uchendu et al., 2023,
"Jump-start reinforcement learning") hands it the whole episode.  The guide is a tool of training
only: a policy trained so contains no guide, and its evaluation flies episodes from step 0 alone.

An episode that ends while the guide flies it (success, divergence, the time limit, or failure when
the env ends episodes on failure) is restarted with a new case and a new h, up to
:data:`MAX_RESTARTS` times; then the learner takes the next one from step 0.

**With a bank of warm starts** (``warm_starts=K``) the guide is flown once, on every entry of the bank
(:class:`GuideRecord`: K episodes in one batch, the episode state recorded at every control step, the
sensor noise of entry j seeded ``seed + j``), and a guided start is a copy: the member's episode is the
guide's recorded episode of its bank entry up to step h (h below the step where that episode ended),
then its own (its own sensor-noise stream from there).  The guide's h steps of an entry then always
see the same sensor noise (K recorded episodes), where without a bank each guided start flies its own.
"""


from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["GuidedStarts", "GuideRecord", "MAX_RESTARTS", "guide_step"]

MAX_RESTARTS = 3
"""Restarts of an episode that ended during its guided steps before the learner gets it from step 0."""


def guide_step(engine, guides: list, ids: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One control step of members ``ids`` of ``engine`` (a :class:`~aerobat_mj.envs.engine.PerchEngine`), each
    flown by its guide ``guides[i]``: it observes as through the env, acts (clipped to [−1, 1], env units)
    and the engine steps with the offsets action × ``scale`` (rad).  Returns the actions (len(ids), 8) and
    whether each member's episode ended in the step (:meth:`~aerobat_mj.envs.engine.PerchEngine.episode_end`).
    The one guided step of live guided starts and of :class:`GuideRecord`."""
    obs = engine.observe(ids)
    act = np.stack([np.clip(np.asarray(guides[i](o), dtype=float), -1.0, 1.0) for i, o in zip(ids, obs, strict=True)])
    out = engine.step(ids, act * scale)
    term, trunc = engine.episode_end(ids, out)
    return act, term | trunc


@dataclass
class GuidedStarts:
    """The guide of :class:`~aerobat_mj.envs.PerchVectorEnv`'s training episodes (module docstring).

    Attributes:
        policy: ``policy(config) -> guide``: builds one guide per member (``config`` the env's
            :class:`~aerobat_mj.envs.PerchConfig`); a guide has ``reset()`` (called at each episode
            start) and ``guide(obs) -> action`` (one observation (OBS_DIM,) to an action (8,) in the
            env's units, [−1, 1], clipped), e.g. :class:`~aerobat_mj.envs.policies.AttitudeControllerPolicy`.
        steps: ``steps(rng) -> h``: the guided control steps of an episode (an int ≥ 0; clamped to
            the episode's length − 1), drawn with ``rng`` at each episode start: the curriculum,
            which may read state the trainer updates.
        seed: seed of ``rng`` (a generator of its own: the members' case and noise streams are the
            env's).
    """

    policy: Callable
    steps: Callable[[np.random.Generator], int]
    seed: int = 0
    rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not callable(self.policy) or not callable(self.steps):
            raise ValueError("GuidedStarts needs policy(config) -> guide and steps(rng) -> int, both callables")
        self.rng = np.random.default_rng(int(self.seed))
        self._records: dict = {}

    def record_for(self, venv) -> GuideRecord:
        """The guide's recorded episodes on ``venv``'s bank of warm starts (recorded on first use, then shared
        by every env of the same settings and bank)."""
        eng = venv.engine
        key = (id(eng.bank), eng.cfg)
        if key not in self._records:
            self._records[key] = GuideRecord(self, eng.cfg, eng.bank, eng.nthread)
        return self._records[key]

    def draw(self, n_steps: int) -> int:
        """One episode's guided steps, checked and clamped to [0, n_steps − 1]."""
        h = self.steps(self.rng)
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 0:
            raise ValueError(f"GuidedStarts.steps must return an int >= 0, got {h!r}")
        return int(min(int(h), n_steps - 1))


class GuideRecord:
    """The guide flown on every entry j of a bank of warm starts (:class:`~aerobat_mj.envs.engine.WarmStarts`),
    from the episode's first step (as a reset from the bank starts it) to its end, its episode state
    recorded after every control step (:meth:`~aerobat_mj.envs.engine.PerchEngine.snapshot`).

    All K entries are flown together, one engine step a control step for those still running (each
    observing and acting as a member of the env: entry j's sensor noise seeded ``guide.seed + j``).

    Attributes:
        end: (K,) the control step at which entry j's episode ended (success, divergence, failure when
            the env ends episodes on failure, or the time limit).
        last_action: (n_steps, K, 8) the guide's action of the step before each recorded state (env units;
            row 0 zeros).
    """

    def __init__(self, guide: GuidedStarts, cfg, bank, nthread: int) -> None:
        from .engine import PerchEngine

        size = bank.size
        eng = PerchEngine(size, cfg, nthread=nthread, warm_starts=size, warm_start_seed=bank.seed)
        if eng.bank is not bank:
            raise ValueError("GuideRecord: the bank is not the shared bank of these settings")
        scale = np.asarray(cfg.action_scale, dtype=float)
        cases = []
        for j in range(size):
            b = bank.cases[j]
            cases.append({**b, "noise_seed": int(guide.seed) + j, "warm_start": j})
        ids = np.arange(size)
        eng.reset(ids, cases)
        pols = [guide.policy(cfg) for _ in range(size)]
        for p in pols:
            p.reset()
        self._episode = eng.snapshot(ids)
        self._states = [self._episode]
        self.end = np.full(size, cfg.n_steps, dtype=int)
        self.last_action = np.zeros((cfg.n_steps, size, 8))
        live = np.ones(size, dtype=bool)
        for k in range(1, cfg.n_steps):
            L = np.flatnonzero(live)
            if not L.size:
                break
            act, ended = guide_step(eng, pols, L, scale)
            self.last_action[k, L] = act
            self.end[L[ended]] = k
            live[L[ended]] = False
            self._states.append(eng.snapshot(ids, episode=False))
        eng.close()

    def state(self, h: int) -> dict:
        """The recorded state after h control steps of every entry (rows: entries), for ``PerchEngine.restore``."""
        return {**self._states[h], "models": self._episode["models"], "case": self._episode["case"]}
