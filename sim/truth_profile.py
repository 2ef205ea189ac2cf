"""Truth profiles: the effects an emulated truth world holds that the model is not told about.

Loaded by ``controller.config.load(path, TruthProfile)`` from ``configs/truth/*.toml``::

    name = "thesis"
    description = "..."
    [[effects]]
    name = "stray_light"
    params = { counts = 7.0 }

Effect names and parameters are those of the effect library (``sim.effects``);
a parameter left out takes its neutral value. ``material`` names the material
of ``material_scale``; ``object`` names what a ``missing_object`` is (e.g.
"rock"), for the truth world that can add the real object to its scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sim.effects import EFFECTS, check_params


@dataclass(frozen=True)
class TruthEffect:
    name: str = field(metadata={"choices": tuple(EFFECTS)})
    params: dict[str, float] = field(default_factory=dict)
    material: str | None = None
    object: str | None = None

    def __post_init__(self):
        spec = EFFECTS[self.name]
        numeric = {k: v for k, v in self.params.items() if k not in spec.selectors}
        if set(self.params) & set(spec.selectors):
            raise ValueError(f"params: {sorted(set(self.params) & set(spec.selectors))[0]} is given as "
                             f"'{sorted(set(self.params) & set(spec.selectors))[0]} = ...' beside params, not in them")
        check_params(self.name, numeric)
        if self.name == "material_scale" and not self.material:
            raise ValueError("material: material_scale needs the material it scales")
        if self.name != "material_scale" and self.material is not None:
            raise ValueError(f"material: {self.name} takes no material")
        if self.name != "missing_object" and self.object is not None:
            raise ValueError(f"object: {self.name} takes no object")

    def operator_params(self) -> dict:
        """The parameters as ``sim.effects.apply`` takes them (the material merged in)."""
        out = dict(self.params)
        if self.material is not None:
            out["material"] = self.material
        return out


@dataclass(frozen=True)
class TruthProfile:
    name: str
    description: str = ""
    effects: list[TruthEffect] = field(default_factory=list)

    def effect_pairs(self) -> list[tuple[str, dict]]:
        """``(name, params)`` pairs for ``sim.effects.apply_all``."""
        return [(e.name, e.operator_params()) for e in self.effects]
