"""The one owner of a run directory: every file a training run writes, and every reader of one, goes through here.

    RUN/config.json               the resolved TrainConfig, with the simulator version it was trained under
    RUN/versions.json             packages and devices
    RUN/summary.json              the final summary (returns per seed, steps, times)
    RUN/metrics.jsonl             phase 1: one row per PPO iteration
    RUN/evals.json                phase 1: deterministic evaluations
    RUN/learning_curve.png        phase 1's curve
    RUN/checkpoints/              phase 1: orbax, the whole train state of every seed (resumable)
    RUN/*_phase2.*, checkpoints_phase2/   the same for phase 2 (the adaptation module ρ), where the method has one
    RUN/policy_seed<i>.msgpack    the deployable policy of seed i, one file (reforma_jax/policy.py)
    RUN/latent.json, RUN/train_command.txt   written by the experiment scripts: phase-2 diagnostics, the command
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any

from reforma_jax.checkpoint import CheckpointError
from reforma_jax.config import TrainConfig, sim_version_of
from reforma_jax.sim.quadrotor import SIM_VERSION

CONFIG, VERSIONS, SUMMARY, LATENT, COMMAND = "config.json", "versions.json", "summary.json", "latent.json", \
    "train_command.txt"
POLICY_SUFFIX = ".msgpack"
_POLICY = re.compile(r"policy_seed(\d+)\.msgpack")
# What the env state of an older simulator version held (sim/quadrotor.py SIM_VERSION): why its checkpoints cannot be
# restored into this one's
_SIM_STATE = {1: "its env state held an mjx.Data"}


class NotARunDirectory(CheckpointError):
    """The path is not a run directory (it has no config.json)."""


@dataclasses.dataclass(frozen=True)
class PhaseFiles:
    """The files of one training phase."""

    checkpoints: Path
    metrics: Path
    evals: Path
    curve: Path


@dataclasses.dataclass(frozen=True)
class RunDir:
    """A run directory's paths (the directory may not exist yet)."""

    path: Path

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))

    @property
    def config(self) -> Path:
        return self.path / CONFIG

    @property
    def versions(self) -> Path:
        return self.path / VERSIONS

    @property
    def summary(self) -> Path:
        return self.path / SUMMARY

    @property
    def latent(self) -> Path:
        return self.path / LATENT

    @property
    def command(self) -> Path:
        return self.path / COMMAND

    def record(self) -> list[Path]:
        """Every file of the run except its checkpoints (what a finished run keeps for evaluation and the record);
        only those that exist."""
        files = [self.config, self.versions, self.summary, self.latent, self.command]
        for name in ("phase1", "phase2"):
            ph = self.phase(name)
            files += [ph.metrics, ph.evals, ph.curve]
        return [f for f in files + self.policies() if f.is_file()]

    def phase(self, name: str) -> PhaseFiles:
        """`name`: "phase1" or "phase2"."""
        if name not in ("phase1", "phase2"):
            raise ValueError(f"unknown phase {name!r}; valid: phase1, phase2")
        sfx = "" if name == "phase1" else "_phase2"
        return PhaseFiles(checkpoints=self.path / f"checkpoints{sfx}", metrics=self.path / f"metrics{sfx}.jsonl",
                          evals=self.path / f"evals{sfx}.json", curve=self.path / f"learning_curve{sfx}.png")

    def policy(self, seed_index: int) -> Path:
        return self.path / f"policy_seed{int(seed_index)}{POLICY_SUFFIX}"

    def policies(self) -> list[Path]:
        """The exported policies, by seed index."""
        found = [(int(m.group(1)), p) for p in self.path.glob("policy_seed*" + POLICY_SUFFIX)
                 if (m := _POLICY.fullmatch(p.name))]
        return [p for _, p in sorted(found)]

    def read_config(self) -> TrainConfig:
        """The run's config; NotARunDirectory if there is none, CheckpointError naming the file if it is invalid."""
        if not self.config.is_file():
            what = "does not exist" if not self.path.exists() else f"has no {CONFIG}"
            raise NotARunDirectory(f"{self.path} is not a run directory (it {what})")
        try:
            return TrainConfig.from_dict(json.loads(self.config.read_text()))
        except (ValueError, TypeError, KeyError) as e:  # json.JSONDecodeError is a ValueError
            raise CheckpointError(f"{self.config} is not a valid run config: {e}") from None

    def sim_version(self) -> int:
        """The simulator version the run was trained under (its config.json's `sim_version`; 1 where it has none);
        NotARunDirectory if there is no config, CheckpointError if it does not parse."""
        if not self.config.is_file():
            self.read_config()  # the NotARunDirectory
        try:
            return sim_version_of(json.loads(self.config.read_text()))
        except (ValueError, TypeError, AttributeError) as e:
            raise CheckpointError(f"{self.config} is not a valid run config: {e}") from None

    def require_current_sim(self) -> None:
        """CheckpointError unless the run was trained under this simulator version: a run of another one holds
        checkpoints of another env state, which cannot be continued (its exported policies can still be evaluated)."""
        version = self.sim_version()
        if version != SIM_VERSION:
            why = f" ({_SIM_STATE[version]})" if version in _SIM_STATE else ""
            todo = ("train it again, or evaluate its exported policies" if version < SIM_VERSION
                    else "continue it with the reforma_jax it was trained with")
            raise CheckpointError(f"{self.path} was trained under simulator version {version}{why}; this reforma_jax "
                                  f"steps version {SIM_VERSION} and cannot continue it: {todo}")

    def require_policies(self) -> list[Path]:
        """The exported policies; CheckpointError if there are none yet."""
        found = self.policies()
        if not found:
            raise CheckpointError(f"{self.path} holds no exported policy (policy_seed*{POLICY_SUFFIX}): has training "
                                  "finished?")
        return found

    def read_summary(self) -> dict[str, Any] | None:
        """The finished run's summary, None while it has none."""
        return json.loads(self.summary.read_text()) if self.summary.is_file() else None


def open_run(path: str | Path) -> tuple[RunDir, TrainConfig]:
    """An existing run directory and its config (NotARunDirectory if `path` is not one)."""
    rd = RunDir(Path(path))
    return rd, rd.read_config()
