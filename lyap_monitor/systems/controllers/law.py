"""The controller-law interface: ``ctrl, c_next = law.step(x_plant, c, params)`` and what a law is built from.

``x_plant`` is the closed loop's state without the controller's own state, in
the layout ``(qpos, qvel, act, held)`` of `lyap_monitor.systems.mjx_robot`;
``c`` (nc,) is the controller's state (an integrator, a policy's previous
action; empty for PD and servos); ``ctrl`` (nu,) is MuJoCo's actuator input,
held over one control period.  ``c`` is part of the tangent space, so its
directions give exponents of their own; the law's derivative is taken by JAX.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Mapping

import mujoco
import numpy as np

from lyap_monitor.errors import UserError
from lyap_monitor.systems.base import ParamSpec



class SpecError(UserError):
    """The model and the controller spec do not fit together, or the spec is malformed; one line."""


StepFn = Callable  # (x_plant (n_plant,), c (nc,), params) -> (ctrl (nu,), c_next (nc,))


@dataclasses.dataclass(frozen=True)
class Law:
    """One controller law.

    Attributes:
      description: what drives the robot, e.g. ``"joint PD on 7 torque actuators"``.
      step: pure JAX ``(x_plant, c, params) -> (ctrl (nu,), c_next (nc,))``.
      c0: the controller state at the start ``(nc,)``.
      state_labels: names of the controller-state tangent coordinates ``(nc,)``.
      params, param_specs: tunable parameters (default values, `ParamSpec` with bounds and units).
      aliases: other names of single entries of ``params`` as a ROS node declares them,
        ``{"gains.<joint>.p": ("Kp", index)}`` (ros2_control's layout), followed by the monitor.
    """

    description: str
    step: StepFn
    c0: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    state_labels: tuple[str, ...] = ()
    params: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)
    param_specs: Mapping[str, ParamSpec] = dataclasses.field(default_factory=dict)
    aliases: Mapping[str, tuple[str, int]] = dataclasses.field(default_factory=dict)

    @property
    def nc(self) -> int:
        return int(np.shape(self.c0)[0])


@dataclasses.dataclass(frozen=True)
class JointActuators:
    """The joints a law drives, each through its one actuator with a joint transmission.

    Attributes (all ``(n,)``):
      names: joint names (model names).
      qpos, dof: the joints' qpos and dof addresses.
      act: the actuator of each joint.
      gear: force per unit ctrl (``gear · gain``) for torque actuators, else 1.
    """

    names: tuple[str, ...]
    qpos: np.ndarray
    dof: np.ndarray
    act: np.ndarray
    gear: np.ndarray


@dataclasses.dataclass(frozen=True)
class Plant:
    """What a law may know of the plant it drives.

    Attributes:
      model: the compiled ``mujoco.MjModel``; label: the model's source (messages).
      spec_label: the controller spec's source (messages).
      dt: control period [s] (timestep × substeps).
      qpos0: start configuration ``(nq,)``.
      joints: the driven joints (`JointActuators`), or ``None``.
      hold: ``x_plant -> ctrl (nu,)``: the held actuators' ctrl set from the state, 0 elsewhere.
      n_held: how many actuators are held.
    """

    model: mujoco.MjModel
    label: str
    spec_label: str
    dt: float
    qpos0: np.ndarray
    joints: JointActuators | None
    hold: Callable
    n_held: int

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nu(self) -> int:
        return int(self.model.nu)

    @property
    def state_dim(self) -> int:
        """Length of ``x_plant``: ``nq + nv + na + n_held``."""
        return int(self.model.nq + self.model.nv + self.model.na) + self.n_held
