"""Load a user's robot model: an MJCF file, a URDF file, or a URDF/MJCF string (``robot_description``).

The result is a `Loaded` record holding an editable ``mujoco.MjSpec`` (the
closed-loop builder locks joints and adds torque motors before compiling),
the robot's name as the model states it (``<mujoco model=…>`` /
``<robot name=…>``; the file stem only when the model names nothing) and the
notes to show the user once.

URDF meshes
-----------
``package://PKG/REL`` mesh URIs are resolved through the ament index
(``ament_index_python``, when importable and the package is installed) and
``file://`` URIs are made plain paths.  A ``<visual>`` or ``<collision>``
whose mesh cannot be resolved is dropped, with one note for all of them: the
dynamics come from the links' ``<inertial>`` elements, which MuJoCo reads as
they are, so only contacts with those meshes are lost.
"""
from __future__ import annotations

import dataclasses
import pathlib
import xml.etree.ElementTree as ET

import mujoco

from lyap_monitor.errors import UserError


class ModelError(UserError):
    """The robot model cannot be read, parsed or compiled; one line."""


@dataclasses.dataclass
class Loaded:
    """A parsed robot model.

    Attributes:
      spec: the ``mujoco.MjSpec`` (not yet compiled; edit, then ``spec.compile()``).
      name: the robot's name from the model.
      source: where it came from (a path, or ``"robot_description"``).
      fmt: ``"mjcf"`` or ``"urdf"``.
      notes: one-line messages for the user (dropped meshes, ...).
    """

    spec: mujoco.MjSpec
    name: str
    source: str
    fmt: str
    notes: tuple[str, ...] = ()


def _first_line(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return " ".join(lines[:2]) if lines else type(exc).__name__


def _resolve_package(uri: str) -> str | None:
    """Absolute path of a ``package://PKG/REL`` URI through the ament index, or ``None``."""
    package, _, rel = uri[len("package://"):].partition("/")
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return None
    try:
        path = pathlib.Path(get_package_share_directory(package)) / rel
    except (PackageNotFoundError, ValueError, LookupError, OSError):  # OSError: AMENT_PREFIX_PATH unset
        return None
    return str(path) if path.is_file() else None


def _prepare_urdf(root: ET.Element) -> tuple[str, list[str]]:
    """URDF text with mesh URIs resolved (or their elements dropped) and MuJoCo compiler settings; notes."""
    dropped: list[str] = []
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for element in list(link.findall(tag)):
                mesh = element.find("geometry/mesh")
                if mesh is None:
                    continue
                uri = mesh.get("filename", "")
                path = (_resolve_package(uri) if uri.startswith("package://")
                        else uri[len("file://"):] if uri.startswith("file://") else uri)
                if path is None or not pathlib.Path(path).is_file():
                    link.remove(element)
                    dropped.append(uri)
                else:
                    mesh.set("filename", str(pathlib.Path(path).resolve()))
    extension = root.find("mujoco")
    if extension is None:
        extension = ET.SubElement(root, "mujoco")
    compiler = extension.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(extension, "compiler")
    compiler.set("strippath", "false")  # resolved mesh paths are absolute
    notes = []
    if dropped:
        notes.append(f"{len(dropped)} mesh geoms dropped (unresolved, e.g. {dropped[0]}); "
                     "dynamics come from the links' <inertial>, contacts with those meshes are lost")
    return ET.tostring(root, encoding="unicode"), notes


def load(source: str | pathlib.Path, *, text: str | None = None) -> Loaded:
    """Parse a robot model.

    Args:
      source: path of an MJCF (``.xml``) or URDF file; with ``text``, only a
        label for messages (e.g. ``"robot_description"``).
      text: the model's XML itself (a URDF or MJCF string), instead of a file.

    Raises:
      ModelError: unreadable file, XML that is neither MJCF nor URDF, or a
        model MuJoCo rejects.
    """
    label = str(source)
    from_file = text is None
    if from_file:
        try:
            text = pathlib.Path(source).read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ModelError(f"cannot read model {label}: {_first_line(exc)}") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ModelError(f"model {label} is not valid XML: {exc}") from None
    notes: list[str] = []
    if root.tag == "robot":
        fmt, name = "urdf", root.get("name")
        text, notes = _prepare_urdf(root)
    elif root.tag == "mujoco":
        fmt, name = "mjcf", root.get("model")
    else:
        raise ModelError(f"model {label}: root element <{root.tag}> is neither <mujoco> (MJCF) nor <robot> (URDF)")
    try:
        if fmt == "mjcf" and from_file:
            spec = mujoco.MjSpec.from_file(label)  # relative includes and asset paths
        else:
            spec = mujoco.MjSpec.from_string(text)
    except ValueError as exc:
        raise ModelError(f"cannot parse model {label}: {_first_line(exc)}") from None
    if not name:
        name = pathlib.Path(label).stem if from_file else "robot"
    return Loaded(spec=spec, name=name, source=label, fmt=fmt, notes=tuple(notes))


def compile_spec(loaded: Loaded) -> mujoco.MjModel:
    """``loaded.spec.compile()``, a `ModelError` with MuJoCo's message if it fails."""
    try:
        return loaded.spec.compile()
    except ValueError as exc:
        raise ModelError(f"cannot compile model {loaded.source}: {_first_line(exc)}") from None
