"""Helpers shared by the ``lyap`` subcommands: parameter files, progress and output."""
from __future__ import annotations

import contextlib
import io
import json
import pathlib
import sys
import time
from typing import Any, Iterator

import numpy as np
import yaml

from lyap_monitor import systems
from lyap_monitor.cli import UsageError


def add_model_arguments(parser) -> None:
    """``--model``, ``--controller`` and ``--keyframe``: a user's robot instead of a registered one."""
    parser.add_argument("--model", default=None,
                        help="the robot's MJCF (.xml) or URDF file, instead of a registered system")
    parser.add_argument("--controller", default=None,
                        help="controller spec (YAML) for --model; without it the model's own actuators "
                             "are the controller")
    parser.add_argument("--keyframe", default=None,
                        help="--model: start keyframe (default 'home' if the model has one, else qpos0)")


def system_from_args(args) -> systems.System:
    """The `System` of ``--model``/``--controller``/``--keyframe``; prints the model's notes to stderr."""
    from lyap_monitor.systems import closed_loop
    system = closed_loop.load(args.model, args.controller, keyframe=args.keyframe)
    for note in system.robot.notes:
        print(f"lyap {args.command}: note: {note}", file=sys.stderr)
    return system


def load_params(system: systems.System, path: str | None) -> dict[str, np.ndarray]:
    """Default parameters of ``system`` updated from a YAML/JSON file of ``name: value``.

    Raises:
      UsageError: unreadable file, not a mapping, unknown key, or invalid value.
    """
    if path is None:
        return {k: np.asarray(v, dtype=np.float64) for k, v in system.params.items()}
    try:
        text = pathlib.Path(path).read_text()
        data = yaml.safe_load(text)  # YAML is a superset of JSON
    except (OSError, yaml.YAMLError) as exc:
        raise UsageError(f"cannot read parameter file {path}: {exc}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise UsageError(f"parameter file {path} must hold a mapping of name: value")
    try:
        return systems.validate_params(system, data)
    except systems.ParameterError as exc:
        raise UsageError(f"{path}: {exc}") from None


@contextlib.contextmanager
def progress(command: str, total: int | None, unit: str, desc: str = "") -> Iterator:
    """A `tqdm` bar on stderr for ``with progress(...) as bar: bar.update(n)``; ``bar.set_postfix_str`` adds text.

    On a terminal the bar is redrawn in place; otherwise (a log, a pipe) it is
    silent and one line ``lyap <command>: <desc> <done>/<total> <unit> in <s> s``
    follows a successful end (an exception prints nothing, so an error stays
    one line).
    """
    from tqdm import tqdm
    start = time.monotonic()
    stream = sys.stderr  # read at each call: a replaced stream is honoured
    quiet = not stream.isatty()
    label = f"lyap {command}" + (f": {desc}" if desc else "")
    # quiet: the bar still counts (a disabled tqdm does not), into a buffer nobody reads
    with tqdm(total=total, unit=unit, desc=label, file=io.StringIO() if quiet else stream,
              mininterval=1e9 if quiet else 0.1, dynamic_ncols=True) as bar:
        yield bar
    if quiet:
        of = "" if total is None else f"/{total}"
        print(f"{label} {bar.n}{of} {unit} in {time.monotonic() - start:.1f} s", file=stream)


def to_jsonable(value: Any) -> Any:
    """numpy arrays and scalars to lists and floats, recursively."""
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def print_json(obj: dict) -> None:
    print(json.dumps(to_jsonable(obj)))
