"""Reader for Acclaim ASF skeletons and AMC motions (the CMU motion-capture files).

Conventions of the files (see ../shared/mocap/README.md and ecosystem-notes 4.3):
- Lengths and root translations are in ASF length units; `:units length 0.45` means
  file value / 0.45 = inches, so metres = value * (1 / 0.45) * 0.0254.
- Angles in degrees. Y is up.
- Bone `direction` is a unit vector in global (rest) coordinates, `axis ax ay az XYZ` is the bone's
  local frame as Euler angles: C = Rz(az) Ry(ay) Rx(ax). An AMC frame gives M = Rz Ry Rx from the
  bone's dof values (x applied first) and the bone's local rotation is C M C^-1.

Errors name the file and the line (`BadFileError`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edgemocap.errors import BadFileError

INCH_M = 0.0254
VALID_DOFS = ("tx", "ty", "tz", "rx", "ry", "rz", "l")


@dataclass(frozen=True)
class AsfBone:
    name: str
    direction: np.ndarray  # (3,) unit vector, global rest frame
    length: float  # ASF length units
    axis_deg: np.ndarray  # (3,) Euler angles of the local frame
    axis_order: str  # e.g. "XYZ"
    dofs: tuple[str, ...]  # e.g. ("rx", "ry", "rz"), in AMC value order
    limits_deg: tuple[tuple[float, float], ...]  # one (min, max) per dof


@dataclass(frozen=True)
class AsfSkeleton:
    """A parsed ASF file. `bones` includes a synthetic 'root' bone of length 0 first."""

    path: str
    name: str
    length_scale: float  # the `:units length` value
    angle_unit: str  # "deg" or "rad"
    root_order: tuple[str, ...]  # e.g. ("tx","ty","tz","rx","ry","rz")
    root_axis_order: str
    root_position: np.ndarray
    root_orientation_deg: np.ndarray
    bones: dict[str, AsfBone]
    parent: dict[str, str | None]  # bone -> parent bone name; root -> None
    children: dict[str, list[str]]

    @property
    def metres_per_unit(self) -> float:
        return (1.0 / self.length_scale) * INCH_M

    def bone_order(self) -> list[str]:
        """Bones in a depth-first order from the root: parents always come before children."""
        order: list[str] = []
        stack = ["root"]
        while stack:
            name = stack.pop()
            order.append(name)
            stack.extend(reversed(self.children.get(name, [])))
        return order


@dataclass
class AmcMotion:
    """A parsed AMC file: per bone, a (n_frames, n_dof) array in the file's units and dof order."""

    path: str
    frame_numbers: np.ndarray
    channels: dict[str, np.ndarray] = field(default_factory=dict)
    fps: float = 120.0  # CMU captures at 120 Hz; AMC files do not store it

    @property
    def n_frames(self) -> int:
        return int(self.frame_numbers.shape[0])


def _fail(path, line_no: int, message: str) -> BadFileError:
    return BadFileError(f"{path}:{line_no}: {message}")


def _floats(path, line_no, tokens, count=None) -> list[float]:
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise _fail(path, line_no, f"expected numbers, got {' '.join(tokens)!r}") from None
    if count is not None and len(values) != count:
        raise _fail(path, line_no, f"expected {count} numbers, got {len(values)}")
    return values


def _read_lines(path) -> list[str]:
    try:
        return Path(path).read_text(encoding="latin-1").splitlines()
    except OSError as exc:
        raise BadFileError(f"{path}: cannot read: {exc.strerror or exc}") from None


def read_asf(path) -> AsfSkeleton:
    """Parse an ASF skeleton file."""
    lines = _read_lines(path)
    section = None
    header: dict[str, list[str]] = {}
    root: dict[str, list[str]] = {}
    bones: dict[str, AsfBone] = {}
    parent: dict[str, str | None] = {"root": None}
    children: dict[str, list[str]] = {}
    current: dict | None = None
    current_start = 0
    in_limits = False
    for line_no, raw in enumerate(lines, start=1):
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        if text.startswith(":"):
            if current is not None:
                raise _fail(path, current_start, "bone block has no 'end'")
            tokens = text.split()
            section = tokens[0][1:]
            if section in ("version", "name"):
                header[section] = tokens[1:]
            continue
        tokens = text.split()
        if section == "units":
            header[tokens[0]] = tokens[1:]
        elif section == "root":
            root[tokens[0]] = tokens[1:]
        elif section == "bonedata":
            key = tokens[0]
            if key == "begin":
                if current is not None:
                    raise _fail(path, line_no, "'begin' inside a bone block")
                current = {"dofs": (), "limits": []}
                current_start = line_no
                in_limits = False
            elif key == "end":
                if current is None:
                    raise _fail(path, line_no, "'end' without 'begin'")
                bone = _finish_bone(path, current_start, current)
                bones[bone.name] = bone
                current = None
                in_limits = False
            elif current is None:
                raise _fail(path, line_no, f"unexpected {key!r} outside a bone block")
            elif key == "limits" or (in_limits and text.startswith("(")):
                rest = text[len("limits"):] if key == "limits" else text
                in_limits = True
                current["limits"].append(_parse_limit(path, line_no, rest))
            else:
                in_limits = False
                current[key] = (line_no, tokens[1:])
        elif section == "hierarchy":
            if tokens[0] in ("begin", "end"):
                continue
            node, kids = tokens[0], tokens[1:]
            if node != "root" and node not in bones:
                raise _fail(path, line_no, f"hierarchy names unknown bone {node!r}")
            for kid in kids:
                if kid not in bones:
                    raise _fail(path, line_no, f"hierarchy names unknown bone {kid!r}")
                if kid in parent:
                    raise _fail(path, line_no, f"bone {kid!r} has two parents")
                parent[kid] = node
            children.setdefault(node, []).extend(kids)
    if current is not None:
        raise _fail(path, current_start, "bone block has no 'end'")
    if not bones:
        raise BadFileError(f"{path}: no :bonedata section with bones; is this an ASF file?")
    orphans = [b for b in bones if b not in parent]
    if orphans:
        raise BadFileError(f"{path}: bones missing from :hierarchy: {', '.join(orphans)}")
    length_scale = float(header.get("length", ["1.0"])[0])
    angle_unit = header.get("angle", ["deg"])[0].lower()
    root_order = tuple(t.lower() for t in root.get("order", "TX TY TZ RX RY RZ".split()))
    bones = {
        "root": AsfBone("root", np.zeros(3), 0.0, np.zeros(3), "XYZ", root_order,
                        tuple((-np.inf, np.inf) for _ in root_order)),
        **bones,
    }
    return AsfSkeleton(
        path=str(path),
        name=" ".join(header.get("name", ["?"])),
        length_scale=length_scale,
        angle_unit=angle_unit,
        root_order=root_order,
        root_axis_order=root.get("axis", ["XYZ"])[0].upper(),
        root_position=np.array([float(v) for v in root.get("position", ["0", "0", "0"])]),
        root_orientation_deg=np.array(
            [float(v) for v in root.get("orientation", ["0", "0", "0"])]
        ),
        bones=bones,
        parent=parent,
        children=children,
    )


def _parse_limit(path, line_no, text) -> tuple[float, float]:
    inner = text.strip().strip("()").replace(",", " ").split()
    if len(inner) != 2:
        raise _fail(path, line_no, f"a limit must be '(min max)', got {text.strip()!r}")
    values = []
    for token in inner:
        token = token.lower()
        if token in ("-inf", "inf", "+inf"):
            values.append(float(token))
        else:
            values.append(_floats(path, line_no, [token])[0])
    return values[0], values[1]


def _finish_bone(path, start_line, fields) -> AsfBone:
    def need(key):
        if key not in fields:
            raise _fail(path, start_line, f"bone block lacks '{key}'")
        return fields[key]

    line_no, name_tokens = need("name")
    name = name_tokens[0]
    line_no, tokens = need("direction")
    direction = np.array(_floats(path, line_no, tokens, 3))
    norm = np.linalg.norm(direction)
    if not norm > 0:
        raise _fail(path, line_no, f"bone {name!r} has a zero direction")
    line_no, tokens = need("length")
    length = _floats(path, line_no, tokens, 1)[0]
    line_no, tokens = need("axis")
    if len(tokens) != 4:
        raise _fail(path, line_no, "axis must be 'ax ay az ORDER'")
    axis = np.array(_floats(path, line_no, tokens[:3], 3))
    axis_order = tokens[3].upper()
    dofs: tuple[str, ...] = ()
    if "dof" in fields:
        line_no, tokens = fields["dof"]
        dofs = tuple(t.lower() for t in tokens)
        bad = [d for d in dofs if d not in VALID_DOFS]
        if bad:
            raise _fail(path, line_no, f"unknown dof {bad[0]!r} (valid: {' '.join(VALID_DOFS)})")
    limits = tuple(fields["limits"])
    if limits and len(limits) != len(dofs):
        raise _fail(path, start_line, f"bone {name!r}: {len(dofs)} dofs but {len(limits)} limits")
    if not limits:
        limits = tuple((-np.inf, np.inf) for _ in dofs)
    return AsfBone(name, direction / norm, length, axis, axis_order, dofs, limits)


def read_amc(path, skeleton: AsfSkeleton | None = None, bone_dofs: dict | None = None) -> AmcMotion:
    """Parse an AMC motion. The dof count per bone is checked against the skeleton when given.

    `bone_dofs` (bone -> number of values) replaces the skeleton for motions without their ASF.
    """
    if skeleton is not None:
        bone_dofs = {name: len(b.dofs) for name, b in skeleton.bones.items()}
    lines = _read_lines(path)
    frame_numbers: list[int] = []
    rows: dict[str, list[list[float]]] = {}
    started = False
    seen_in_frame: set[str] = set()
    for line_no, raw in enumerate(lines, start=1):
        text = raw.split("#", 1)[0].strip()
        if not text or text.startswith(":"):
            continue
        tokens = text.split()
        if len(tokens) == 1 and tokens[0].lstrip("-").isdigit():
            frame_numbers.append(int(tokens[0]))
            started = True
            seen_in_frame = set()
            continue
        if not started:
            raise _fail(path, line_no, f"data before the first frame number: {text[:40]!r}")
        name = tokens[0]
        values = _floats(path, line_no, tokens[1:])
        if bone_dofs is not None:
            if name not in bone_dofs:
                raise _fail(path, line_no, f"unknown bone {name!r} (not in the skeleton)")
            if len(values) != bone_dofs[name]:
                raise _fail(path, line_no,
                            f"bone {name!r} has {len(values)} values, skeleton says "
                            f"{bone_dofs[name]}")
        if name in seen_in_frame:
            raise _fail(path, line_no, f"bone {name!r} twice in frame {frame_numbers[-1]}")
        seen_in_frame.add(name)
        series = rows.setdefault(name, [])
        if len(series) != len(frame_numbers) - 1:
            raise _fail(path, line_no, f"bone {name!r} is missing from an earlier frame")
        series.append(values)
    if not frame_numbers:
        raise BadFileError(f"{path}: no frames; is this an AMC file?")
    n = len(frame_numbers)
    channels = {}
    for name, series in rows.items():
        if len(series) != n:
            raise BadFileError(f"{path}: bone {name!r} is missing from the last frame(s)")
        channels[name] = np.asarray(series, dtype=np.float64).reshape(n, -1)
    return AmcMotion(str(path), np.asarray(frame_numbers), channels)
