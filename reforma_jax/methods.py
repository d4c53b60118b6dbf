"""Every method of the paper as data (SPEC §7): one `Method` record each, over the same pieces.

A record says how many adversaries the protagonist trains against (the herd, m) and how many of them attack at a
time (worst k, paper eq. 3), how each episode's adversary strength α is drawn in training, what the protagonist
sees (π(s_t, ā_{t−1}) or π(s_t, ā_{t−1}, z_t) with z_t from an encoder) and whether a second phase trains an
adaptation module ρ that replaces the privileged latent at deployment. `training/` builds its programs from the
record; the PPO core (rl/ppo.py, rl/rollout.py, rl/networks.py) knows none of this.

Adding a method is one `register(Method(...))` call (tests/test_methods.py registers a toy one); the CLIs (`train`,
`evaluate`, `reproduce`, `render`) reach a method registered in a module of your own with `--import MODULE`
(`import_modules`).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from reforma_jax.rl import rma
from reforma_jax.rl.networks import Encoder

DEFAULT = "reforma"  # what `python -m reforma_jax.train hover` trains


def _factor_encoder(cfg: Any) -> Encoder:
    return rma.factor_encoder(int(cfg.latent_dim), tuple(cfg.encoder_hidden))


@dataclasses.dataclass(frozen=True)
class Method:
    """One learner of the paper, as data.

    name: the `--method` value.
    herd_size, worst_k: m adversaries, k of which attack each iteration (an int, or a share of m such as "30%");
      0, 0: no adversary.
    alpha: training α ~ U[lo, hi] × α_train per episode: (0, 0) none, (1, 1) fixed α_train, (0, 1.2) REFORMA's range.
    encoder: cfg → the protagonist's `networks.Encoder` (its latent z_t); None: π(s_t, ā_{t−1}).
    latent_dim: z_t's size when there is an encoder (the default of `TrainConfig.latent_dim`).
    adaptation: phase 2's ρ variant (rl/rma.py: "reforma" reads ā, "reforma-n" does not); None: one phase.
    """

    name: str
    summary: str
    herd_size: int = 0
    worst_k: int | str = 0
    alpha: tuple[float, float] = (0.0, 0.0)
    encoder: Callable[[Any], Encoder] | None = None
    latent_dim: int = 0
    adaptation: str | None = None

    def __post_init__(self):
        lo, hi = self.alpha
        if not 0.0 <= lo <= hi:
            raise ValueError(f"method {self.name}: alpha scale must satisfy 0 <= lo <= hi, got {self.alpha}")
        if (self.herd_size == 0) != (hi == 0.0):
            raise ValueError(f"method {self.name}: a herd needs a training α > 0 and α > 0 needs a herd")
        if self.adaptation is not None and (self.encoder is None or self.adaptation not in rma.VARIANTS):
            raise ValueError(f"method {self.name}: adaptation needs an encoder and one of {rma.VARIANTS}")
        if (self.encoder is None) != (self.latent_dim == 0):
            raise ValueError(f"method {self.name}: an encoder needs latent_dim >= 1, and latent_dim an encoder")

    @property
    def phases(self) -> tuple[str, ...]:
        return ("phase1", "phase2") if self.adaptation else ("phase1",)

    def alpha_range(self, alpha_train: float) -> tuple[float, float]:
        """The per-episode training α range for this method at α_train (clipped to [0, 1])."""
        lo, hi = self.alpha
        return min(1.0, lo * alpha_train), min(1.0, hi * alpha_train)


METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add `method` to the table (`--method NAME` then trains it); a name may be registered once."""
    if method.name in METHODS and METHODS[method.name] != method:
        raise ValueError(f"method {method.name!r} is already registered")
    METHODS[method.name] = method
    return method


IMPORT_HINT = "pass --import MODULE that registers it"
IMPORT_HELP = ("import MODULE first (repeatable): a module on the Python path (the working directory included) or a "
               ".py file; the methods it registers (reforma_jax.methods.register) can then be named")


def get(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; valid: {', '.join(METHODS)} (a method of your own: "
                         f"{IMPORT_HINT})")
    return METHODS[name]


def parse_list(text: str) -> list[str]:
    """Comma-separated method names (a script's --methods) → the names, each registered (`get`'s error if not)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        get(n)
    return names


def require_registered(name: Any, where: str) -> None:
    """ValueError "WHERE: unknown method X: pass --import MODULE that registers it" unless `name` is registered: what
    a run directory naming a method of a module not imported says."""
    if isinstance(name, str) and name not in METHODS:
        raise ValueError(f"{where}: unknown method {name!r}: {IMPORT_HINT} (registered: {', '.join(METHODS)})")


def check_config(path: str | Path) -> None:
    """`require_registered` for the method a run's config.json names; nothing where the file cannot be read as a JSON
    object (the run directory's own reader says what is wrong with it)."""
    try:
        name = json.loads(Path(path).read_text()).get("method")
    except (OSError, ValueError, AttributeError):
        return
    require_registered(name, str(Path(path).parent))


def import_modules(specs: Iterable[str]) -> list[str]:
    """Import each `--import` value, in order, so that the methods it registers (`register`) are known: a module
    name (`my_methods`, `pkg.methods`: found on sys.path, which for `python -m` includes the working directory) or a
    Python file (`./my_methods.py`: a path ending in .py, imported under its stem). Returns the imported modules'
    names. A module that cannot be imported, or raises while it runs, is a ValueError naming it."""
    done = []
    for spec in specs:
        spec = spec.strip()
        if not spec:
            raise ValueError("--import: empty module name")
        try:
            if spec.endswith(".py") or "/" in spec or "\\" in spec:
                name = _import_file(Path(spec))
            else:  # the working directory too, as `python -m` has it (not where main() is called from a script)
                if os.getcwd() not in sys.path and "" not in sys.path:
                    sys.path.append(os.getcwd())
                name = importlib.import_module(spec).__name__
        except Exception as e:  # noqa: BLE001 (whatever the user's module raises is reported in one line)
            raise ValueError(f"--import {spec}: cannot import it ({type(e).__name__}: {e})") from None
        done.append(name)
    return done


def _import_file(path: Path) -> str:
    """Import a Python file as the module named by its stem (once: a file already imported is not run again)."""
    path = path.expanduser().resolve()
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    name = path.stem
    loaded = sys.modules.get(name)
    if loaded is not None and getattr(loaded, "__file__", None) and Path(loaded.__file__).resolve() == path:
        return name
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path} is not a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return name


def phase1_twin(name: str) -> str | None:
    """The earlier method of the table whose phase 1 is this method's own (everything but phase 2's ρ agrees:
    REFORMA-n → REFORMA), or None. Such a pair trains the same phase-1 program on the same seeds, so the second may
    start phase 2 from the first's phase-1 checkpoint (`train.run(..., phase1_from=...)`)."""
    spec = get(name)
    if spec.adaptation is None:
        return None
    key = dataclasses.replace(spec, name="", summary="", adaptation="reforma")
    for other in METHODS.values():
        if other.name == name:
            return None
        if other.adaptation is not None and dataclasses.replace(other, name="", summary="",
                                                                 adaptation="reforma") == key:
            return other.name
    return None


def names() -> tuple[str, ...]:
    """The registered methods in table order (the paper's, then any added)."""
    return tuple(METHODS)


register(Method("ppo", "PPO with the same physical randomization, no adversary"))
register(Method("rarl", "RARL: one adversary at fixed α_train", herd_size=1, worst_k=1, alpha=(1.0, 1.0)))
register(Method("rolah", "ROLAH: a herd of 10, the worst 3 attack, fixed α_train", herd_size=10, worst_k="30%",
                alpha=(1.0, 1.0)))
register(Method("rolah-dr", "ROLAH-DR (ablation, SPEC §7): REFORMA's herd and α ~ U[0, 1.2 α_train], no μ, no ρ",
                herd_size=10, worst_k="30%", alpha=(0.0, 1.2)))
register(Method("reforma", "REFORMA: ROLAH's herd, α ~ U[0, 1.2 α_train], factor encoder μ, then ρ(s, ā, a^p)",
                herd_size=10, worst_k="30%", alpha=(0.0, 1.2), encoder=_factor_encoder, latent_dim=8,
                adaptation="reforma"))
register(Method("reforma-n", "REFORMA-n: REFORMA whose ρ does not read the attacked action ā", herd_size=10,
                worst_k="30%", alpha=(0.0, 1.2), encoder=_factor_encoder, latent_dim=8, adaptation="reforma-n"))
