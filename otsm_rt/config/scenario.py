"""A scenario: a controller and a plant that must agree (node id, perturbation bound)."""

from __future__ import annotations

from dataclasses import dataclass, field

from .controller import ControllerConfig
from .fields import _fail, _FieldError, _positive, _rekey, _set, _str, _sub
from .plant import PlantConfig, _check_bound


@dataclass(frozen=True)
class Scenario:
    """A controller + plant pair for the simulator and the bench."""

    name: str
    description: str = ""
    duration_s: float = 2.0
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    source: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        _str(self.name, "name")
        _str(self.description, "description", allow_empty=True)
        _set(self, "duration_s", _positive(self.duration_s, "duration_s"))
        _sub(self, "controller", ControllerConfig)
        _sub(self, "plant", PlantConfig)
        c, p = self.controller, self.plant
        if p.node_id != c.node_id:
            _fail("plant.axis.node_id",
                  f"{p.node_id} differs from controller.axis.node_id ({c.node_id}); "
                  "they would not hear each other on the bus")
        if not p.allow_unbounded_perturbation:
            try:
                _check_bound(p, c.force_bound, "controller.force_bound", "perturbation")
            except _FieldError as e:
                raise _rekey(e, "plant") from None
        if self.source is not None:
            _set(self, "source", str(self.source))
