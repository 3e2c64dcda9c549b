"""Which robot a node runs: a built-in one (``robot``) or the user's own model.

`ModelSettings` is the table the simulator and the monitor both declare
before their own: ``model`` (an MJCF or URDF file), ``controller`` (a
controller spec, `lyap_monitor.systems.closed_loop`) and
``robot_description`` (the URDF text, as ``robot_state_publisher`` serves
it).  With a model the node's robot name is the model's (``<mujoco
model=…>`` / ``<robot name=…>``), which is then the default of ``robot``.
"""
from __future__ import annotations

import dataclasses

from lyap_monitor import systems
from lyap_monitor.settings import check, setting
from lyap_monitor.systems import closed_loop


@dataclasses.dataclass(frozen=True)
class ModelSettings:
    """The user's robot model ('' everywhere: the built-in ``robot``)."""

    model: str = setting("", "the user's robot model: an MJCF or URDF file ('' = the built-in robot)")
    controller: str = setting("", "controller spec (YAML) of the model ('' = the model's own actuators "
                              "are the controller)")
    robot_description: str = setting("", "the robot's URDF text, as robot_state_publisher serves it "
                                     "('' = unused)")

    def __post_init__(self):
        check(self)
        if self.model and self.robot_description:
            raise systems.ParameterError("give either model or robot_description, not both")
        if self.controller and not self.given:
            raise systems.ParameterError("controller needs a model or a robot_description")

    @property
    def given(self) -> bool:
        """A user's model is to be used."""
        return bool(self.model or self.robot_description)


def load_model(settings: ModelSettings, logger) -> systems.System | None:
    """The user's closed loop (its notes logged once), or ``None`` without a model.

    Raises:
      UserError: a model or spec that cannot be used (one line).
    """
    if not settings.given:
        return None
    text = settings.robot_description or None
    system = closed_loop.load(settings.model or "robot_description", settings.controller or None, text=text)
    for note in system.robot.notes:
        logger.warning(note)
    return system


def choose(robot: str, user: systems.System | None) -> systems.System:
    """The system a node runs: ``user`` (``robot`` must name it) or the built-in ``robot``.

    Raises:
      systems.ParameterError: a robot name that does not fit.
    """
    if user is not None:
        if robot != user.name:
            raise systems.ParameterError(f"robot {robot!r} does not name the model, whose name is "
                                         f"{user.name!r}; leave robot unset with a model")
        return user
    if robot not in systems.robot_names():
        raise systems.ParameterError(f"robot {robot!r} is not one of {systems.robot_names()} "
                                     "(or give a model)")
    return systems.get(robot)
