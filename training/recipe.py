"""Training recipes: PPO in stages, where the physics is, selected on validation plants.

A recipe (a TOML file, `RECIPE_DIR`/NAME.toml or any path; `load_recipe`) names the env keywords
shared by its stages, the stages in order (each an env id, an env-step budget, its own env
keywords and PPO settings) and the validation plants. `training.recipe_run.run_recipe` trains it
(stages, validation, selection, resumable state: see there). This module only reads and checks
recipes, so that a bad one is refused before anything compiles.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
from pathlib import Path

from .common import check_int, json_default

RECIPE_DIR = Path(__file__).parent / "recipes"
_ENV_IDS = {"m0": "epcjax/ClutchM0-v0", "m1": "epcjax/ClutchM1-v0", "m2": "epcjax/ClutchM2-v0"}


@dataclasses.dataclass(frozen=True)
class Stage:
    """One training stage.

    Attributes:
        name: the stage's name (a folder name: letters, digits, ``-``, ``_``).
        env_id: ``epcjax/ClutchM0-v0``, ``-M1-`` or ``-M2-``.
        steps: env-step budget (rounded up to whole chunks) [-].
        env: env keywords of this stage (over the recipe's shared ones); ``plant``: a table of
            MODEL.md symbols set on the model's default parameters.
        ppo: rejax PPO settings (`training.ppo.PPO_DEFAULTS` keys) over the defaults.
        chunk_steps: env steps per jitted chunk (a whole number of PPO iterations) [-].
        validate_every: validate after every this many chunks (0: only at the stage's end) [-].
    """

    name: str
    env_id: str
    steps: int
    env: dict
    ppo: dict
    chunk_steps: int
    validate_every: int = 0

    @property
    def model(self) -> str:
        return self.env_id.lower().split("clutch")[-1][:2]


@dataclasses.dataclass(frozen=True)
class Recipe:
    """A staged PPO recipe (module docstring).

    Attributes:
        name: the recipe's name.
        description: one paragraph.
        seeds: the seeds `run_recipe` trains by default.
        env: env keywords shared by every stage (`envs.gym_env.build`).
        stages: the stages, in order.
        hidden, activation: the actor's and critic's MLP.
        fast_compile: compile the PPO chunks with `envs.jit.FAST_COMPILE_OPTIONS` (short runs).
        validation: ``plants`` (number of validation plants), ``randomize`` (their strength in
            [0, 1]), ``noise`` (sensor noise factor on Table 2.7), ``t_max`` (each test cut to
            its first t_max seconds; 0: the whole tests, 9 s and 18 s).
        source: the file it was read from.
    """

    name: str
    description: str
    seeds: tuple[int, ...]
    env: dict
    stages: tuple[Stage, ...]
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    fast_compile: bool = False
    validation: dict = dataclasses.field(default_factory=lambda: {"plants": 3, "randomize": 1.0, "noise": 0.0,
                                                                          "t_max": 0.0})
    source: str = ""

    def as_dict(self) -> dict:
        """JSON-able: what ``OUT/recipe.json`` records (and a resume compares), without ``source``."""
        d = dataclasses.asdict(self)
        d.pop("source")
        return json.loads(json.dumps(d, default=json_default))


def recipe_names() -> list[str]:
    """The recipes shipped in `RECIPE_DIR`."""
    return sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))


def load_recipe(name_or_path: str | os.PathLike) -> Recipe:
    """The recipe named ``name_or_path`` (a file of `RECIPE_DIR`) or read from that TOML path.

    Raises ValueError for an unknown name (listing the known ones), an unreadable or malformed
    file, and any key or value out of range (naming it and the allowed range)."""
    text = str(name_or_path)
    path = Path(text)
    if not (path.suffix == ".toml" or os.sep in text or "/" in text):
        if text not in recipe_names():
            raise ValueError(f"unknown recipe {text!r}; known recipes: {', '.join(recipe_names())} (or a path to a .toml file)")
        path = RECIPE_DIR / f"{text}.toml"
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"no recipe file at {str(path)!r}") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"cannot read recipe {str(path)!r}: {err}") from None
    return _parse(raw, str(path))


def _parse(raw: dict, source: str) -> Recipe:
    from .ppo import PPO_DEFAULTS

    where = f"recipe {source!r}"
    allowed = {"name", "description", "seeds", "env", "stage", "hidden", "activation", "validation", "fast_compile"}
    unknown = set(raw) - allowed
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    seeds = raw.get("seeds", [0])
    if not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and s >= 0 for s in seeds)):
        raise ValueError(f"{where}: seeds must be a non-empty list of integers >= 0, got {seeds!r}")
    stages_raw = raw.get("stage", [])
    if not (isinstance(stages_raw, list) and stages_raw):
        raise ValueError(f"{where}: needs at least one [[stage]] table")
    stages = []
    for j, s in enumerate(stages_raw):
        sw = f"{where}, stage {j + 1}"
        extra = set(s) - {"name", "env_id", "steps", "env", "ppo", "chunk_steps", "validate_every"}
        if extra:
            raise ValueError(f"{sw}: unknown key(s) {sorted(extra)}")
        env_id = s.get("env_id", "")
        if env_id not in _ENV_IDS.values():
            raise ValueError(f"{sw}: env_id must be one of {sorted(_ENV_IDS.values())}, got {env_id!r}")
        name = s.get("name", f"stage{j + 1}")
        if not (isinstance(name, str) and name and all(c.isalnum() or c in "-_" for c in name)):
            raise ValueError(f"{sw}: name must be letters, digits, '-' or '_', got {name!r}")
        ppo = dict(s.get("ppo", {}))
        bad = set(ppo) - set(PPO_DEFAULTS)
        if bad:
            raise ValueError(f"{sw}: unknown PPO setting(s) {sorted(bad)}; allowed: {sorted(PPO_DEFAULTS)}")
        cfg = dict(PPO_DEFAULTS, **ppo)
        for key in ("num_envs", "num_steps", "num_epochs", "num_minibatches"):
            check_int(f"{sw}: ppo.{key}", cfg[key], 1)
        steps = s.get("steps")
        check_int(f"{sw}: steps", steps, 1)
        chunk = s.get("chunk_steps", 8 * cfg["num_envs"] * cfg["num_steps"])
        check_int(f"{sw}: chunk_steps", chunk, cfg["num_envs"] * cfg["num_steps"])
        every = s.get("validate_every", 0)
        check_int(f"{sw}: validate_every", every, 0)
        stages.append(Stage(name, env_id, steps, dict(s.get("env", {})), cfg, chunk // (cfg["num_envs"] * cfg["num_steps"])
                            * cfg["num_envs"] * cfg["num_steps"], every))  # fmt: skip
    if len({s.name for s in stages}) != len(stages):
        raise ValueError(f"{where}: stage names must differ, got {[s.name for s in stages]}")
    val = {"plants": 3, "randomize": 1.0, "noise": 0.0, "t_max": 0.0, **raw.get("validation", {})}
    if set(val) - {"plants", "randomize", "noise", "t_max"}:
        raise ValueError(f"{where}: unknown validation key(s) {sorted(set(val) - {'plants', 'randomize', 'noise', 't_max'})}")
    check_int(f"{where}: validation.plants", val["plants"], 1)
    if not (isinstance(val["randomize"], (int, float)) and 0.0 <= val["randomize"] <= 1.0):
        raise ValueError(f"{where}: validation.randomize must lie in [0, 1], got {val['randomize']!r}")
    if not (isinstance(val["noise"], (int, float)) and math.isfinite(val["noise"]) and val["noise"] >= 0):
        raise ValueError(f"{where}: validation.noise must be a finite number >= 0, got {val['noise']!r}")
    if not (isinstance(val["t_max"], (int, float)) and math.isfinite(val["t_max"]) and val["t_max"] >= 0):
        raise ValueError(f"{where}: validation.t_max must be a finite number of seconds >= 0 (0: the whole tests), "
                         f"got {val['t_max']!r}")  # fmt: skip
    hidden = tuple(raw.get("hidden", (64, 64)))
    if not (hidden and all(isinstance(h, int) and h >= 1 for h in hidden)):
        raise ValueError(f"{where}: hidden must be a list of layer widths >= 1, got {list(hidden)!r}")
    recipe = Recipe(name=str(raw.get("name", Path(source).stem)), description=str(raw.get("description", "")),
                    seeds=tuple(seeds), env=dict(raw.get("env", {})), stages=tuple(stages), hidden=hidden,
                    activation=str(raw.get("activation", "tanh")), fast_compile=bool(raw.get("fast_compile", False)),
                    validation=val, source=source)  # fmt: skip
    from envs.gym_env import build

    for st in recipe.stages:  # every stage's env must build (unknown keywords, ranges), before anything runs
        try:
            build(st.model, **stage_env_kwargs(recipe, st))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}, stage {st.name!r}: {err}") from None
    return recipe


def stage_env_kwargs(recipe: Recipe, stage: Stage) -> dict:
    """The env keywords of ``stage``: the recipe's shared ``env`` updated by the stage's, with a
    ``plant`` table turned into the model's MODEL.md `Params` with those symbols replaced."""
    from epcjax.params import default_params, replace

    kw = {**recipe.env, **stage.env}
    if "plant" in kw:
        values = dict(kw["plant"])
        try:
            kw["plant"] = replace(default_params(stage.model), **values)
        except (KeyError, AttributeError, TypeError) as err:
            raise ValueError(f"stage {stage.name!r}: env.plant names an unknown parameter ({err}); "
                             "see docs/parameters.md for the symbols") from None  # fmt: skip
    return kw


