"""Flight folders on disk: read (:func:`load_flight`) and write (:class:`FlightWriter`).

A flight folder (the format is documented in docs/flight-format.md)::

    camera.yaml        width, height, fx, fy, cx, cy, dist [k1 k2 p1 p2 k3], mount [roll pitch yaw] deg
    frames.csv         header ``t,file`` (image files, PNG/JPG, relative paths)
                       or ``t,index`` (frame index into the one video file of the folder)
    telemetry.csv      header ``t,roll,pitch,yaw,altitude`` (s, rad, rad, rad, m above ground);
                       any rate, not aligned with frames; an empty cell = no sample of that
                       quantity in that row (e.g. attitude at 50 Hz, rangefinder at 20 Hz)
      -- or --
    *.tlog             MAVLink telemetry log: ATTITUDE + DISTANCE_SENSOR (cm) or
                       GLOBAL_POSITION_INT.relative_alt (mm); t = time_boot_ms / 1000
    groundtruth.tum    optional: ``t x y z qx qy qz qw`` (local NED, body FRD attitude)
    meta.yaml          optional: free-form description (route, seed, preset, ...)
    georef.yaml        optional: ``lat``, ``lon`` (deg WGS84) of the ground point below the camera
                       at the first frame (where the VO's frame starts), ``heading_deg`` (the
                       local frame's x axis from true north, clockwise; default 0 = NED)

Every problem with a folder raises :class:`FlightFormatError` naming the file, the line (1-based)
and what was expected. This is shell code (file I/O); the VO core never sees a path.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from companion.core.attitude import quat_from_euler
from companion.core.geometry import Camera

__all__ = [
    "FlightFormatError",
    "check_flight_target",
    "Georef",
    "read_georef",
    "Telemetry",
    "Flight",
    "load_flight",
    "FlightWriter",
    "write_tum",
    "read_tum",
    "quat_xyzw_from_euler",
    "VIDEO_SUFFIXES",
    "IMAGE_SUFFIXES",
]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "dist", "mount")
TELEMETRY_COLUMNS = ("t", "roll", "pitch", "yaw", "altitude")


class FlightFormatError(ValueError):
    """A flight folder is incomplete or corrupt. ``file`` and ``line`` (1-based, or None) say where."""

    def __init__(self, file: str | os.PathLike, line: int | None, message: str):
        self.file = str(file)
        self.line = line
        self.detail = message
        where = f"{self.file}:{line}" if line is not None else self.file
        super().__init__(f"{where}: {message}")


# --------------------------------------------------------------------------------------------
@dataclass
class Telemetry:
    """Telemetry samples, one per row, in time order.

    t (M,) s; roll, pitch, yaw (M,) rad (MAVLink ATTITUDE convention); altitude (M,) m above ground.
    NaN where a row carries no sample of that quantity (attitude and altitude come at their own
    rates). Use :meth:`attitude_samples` / :meth:`altitude_samples` for the valid ones.
    """
    t: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    yaw: np.ndarray
    altitude: np.ndarray
    source: str = ""
    nan_cells: int = 0          # cells written as NaN (read as "no sample", like an empty cell)

    def __len__(self) -> int:
        return len(self.t)

    def attitude_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), rpy (K, 3) rad) of the rows that carry an attitude."""
        ok = np.isfinite(self.roll) & np.isfinite(self.pitch) & np.isfinite(self.yaw)
        return self.t[ok], np.stack([self.roll[ok], self.pitch[ok], self.yaw[ok]], axis=1)

    def altitude_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), altitude (K,) m) of the rows that carry an altitude."""
        ok = np.isfinite(self.altitude)
        return self.t[ok], self.altitude[ok]


@dataclass(frozen=True)
class Georef:
    """Where a flight starts on the earth (georef.yaml): lat, lon deg WGS84 of the ground point
    below the camera at the first frame (the VO frame's origin); heading_deg: the local frame's
    x axis from true north, clockwise (0: the local frame is NED, as the VO's is)."""
    lat: float
    lon: float
    heading_deg: float = 0.0

    def to_dict(self) -> dict:
        return {"lat": self.lat, "lon": self.lon, "heading_deg": self.heading_deg}


def read_georef(p: str | os.PathLike) -> Georef:
    """Read and check a georef.yaml (FlightFormatError naming what is wrong)."""
    import yaml
    p = Path(p)
    try:
        d = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise FlightFormatError(p, _yaml_line(e), f"not valid YAML: {e}") from None
    if not isinstance(d, dict):
        raise FlightFormatError(p, None, "expected a mapping with lat, lon (deg) and optional heading_deg")
    unknown = sorted(set(d) - {"lat", "lon", "heading_deg"})
    if unknown:
        raise FlightFormatError(p, None, f"unknown key(s) {', '.join(unknown)}; known: lat, lon, heading_deg")
    for k in ("lat", "lon"):
        if k not in d:
            raise FlightFormatError(p, None, f"missing {k} (deg WGS84 of the start's ground point)")
    vals = {}
    for k in ("lat", "lon", "heading_deg"):
        v = d.get(k, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise FlightFormatError(p, None, f"{k} = {v!r} must be a finite number (degrees)")
        vals[k] = float(v)
    if not (-90 <= vals["lat"] <= 90 and -180 <= vals["lon"] <= 180):
        raise FlightFormatError(p, None, f"lat = {vals['lat']}, lon = {vals['lon']}: latitude must be "
                                "in [-90, 90] and longitude in [-180, 180] degrees")
    return Georef(**vals)


@dataclass
class Flight:
    """A flight folder loaded into memory (frames stay on disk until :meth:`iter_frames`).

    root: the folder. camera: intrinsics and mount. frame_times (N,) s. telemetry: see
    :class:`Telemetry`. groundtruth: None or (M, 8) TUM rows ``t x y z qx qy qz qw``, local NED,
    body FRD attitude. meta: contents of meta.yaml (or {}). georef: georef.yaml (or None).
    """
    root: Path
    camera: Camera
    frame_times: np.ndarray
    telemetry: Telemetry
    groundtruth: np.ndarray | None
    frame_files: list[Path] | None = None       # image frames, or
    video: Path | None = None                    # a video file with
    frame_indices: np.ndarray | None = None      # these frame indices
    meta: dict = field(default_factory=dict)
    georef: Georef | None = None

    def __len__(self) -> int:
        return len(self.frame_times)

    @property
    def duration(self) -> float:
        return float(self.frame_times[-1] - self.frame_times[0]) if len(self) else 0.0

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[float, np.ndarray]]:
        """Yield (t s, image (H, W) uint8 gray) for frames[start:stop], in file order."""
        import cv2
        stop = len(self) if stop is None else min(stop, len(self))
        frames_csv = self.root / "frames.csv"
        if self.frame_files is not None:
            for i in range(start, stop):
                img = cv2.imread(str(self.frame_files[i]), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise FlightFormatError(frames_csv, i + 2,
                                            f"cannot decode image {self.frame_files[i].name!r} "
                                            "(corrupt or not a PNG/JPG)")
                yield float(self.frame_times[i]), img
            return
        cap = cv2.VideoCapture(str(self.video))
        if not cap.isOpened():
            raise FlightFormatError(self.video, None, "cannot open the video (unsupported codec?)")
        try:
            pos = 0
            for i in range(start, stop):
                want = int(self.frame_indices[i])
                if want < pos:  # out of order: seek
                    cap.set(cv2.CAP_PROP_POS_FRAMES, want)
                    pos = want
                img = None
                while pos <= want:
                    ok, img = cap.read()
                    if not ok:
                        raise FlightFormatError(frames_csv, i + 2,
                                                f"video {self.video.name!r} has no frame {want} "
                                                f"(it ended after {pos} frames)")
                    pos += 1
                if img.ndim == 3:
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                yield float(self.frame_times[i]), img
        finally:
            cap.release()


# --------------------------------------------------------------------------------------------
def load_flight(path: str | os.PathLike) -> Flight:
    """Read a flight folder. Raises :class:`FlightFormatError` (file, line, what is wrong)."""
    root = Path(path)
    if not root.is_dir():
        raise FlightFormatError(root, None, "no such flight folder (expected a directory with "
                                "camera.yaml, frames.csv and telemetry.csv or a .tlog)")
    camera = _read_camera(root / "camera.yaml")
    times, files, video, indices = _read_frames(root)
    telemetry = _read_telemetry(root)
    gt = None
    if (root / "groundtruth.tum").exists():
        gt = read_tum(root / "groundtruth.tum")
    meta = {}
    if (root / "meta.yaml").exists():
        import yaml
        try:
            meta = yaml.safe_load((root / "meta.yaml").read_text()) or {}
        except yaml.YAMLError as e:
            raise FlightFormatError(root / "meta.yaml", _yaml_line(e), f"not valid YAML: {e}") from None
    georef = read_georef(root / "georef.yaml") if (root / "georef.yaml").exists() else None
    return Flight(root=root, camera=camera, frame_times=times, telemetry=telemetry, groundtruth=gt,
                  frame_files=files, video=video, frame_indices=indices, meta=meta, georef=georef)


def _yaml_line(e) -> int | None:
    mark = getattr(e, "problem_mark", None)
    return mark.line + 1 if mark is not None else None


def _read_camera(p: Path) -> Camera:
    import yaml
    if not p.is_file():
        raise FlightFormatError(p, None, "missing; expected camera.yaml with keys "
                                + ", ".join(CAMERA_KEYS))
    text = p.read_text(encoding="utf-8", errors="replace")
    try:
        node = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        # one line: the problem and its column (PyYAML's message spans several, with a caret)
        mark = getattr(e, "problem_mark", None)
        what = " ".join(str(x) for x in (getattr(e, "context", None), getattr(e, "problem", None)) if x)
        where = f" (column {mark.column + 1})" if mark is not None else ""
        raise FlightFormatError(p, _yaml_line(e), f"not valid YAML: {what or e}{where}") from None
    if not isinstance(data, dict):
        raise FlightFormatError(p, 1, "expected a mapping of keys (width: 640, fx: 500.0, ...)")
    lines = {}
    if node is not None and hasattr(node, "value"):
        for k, v in node.value:
            lines[k.value] = k.start_mark.line + 1
    unknown = sorted(set(data) - set(CAMERA_KEYS))
    if unknown:
        raise FlightFormatError(p, lines.get(unknown[0]), f"unknown key {unknown[0]!r}; "
                                f"known keys: {', '.join(CAMERA_KEYS)}")
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise FlightFormatError(p, None, f"missing key(s) {', '.join(missing)}; expected "
                                + ", ".join(CAMERA_KEYS))
    kw = {}
    for k in ("width", "height"):
        v = data[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise FlightFormatError(p, lines.get(k), f"{k} = {v!r}: expected a positive whole "
                                    "number of pixels")
        kw[k] = v
    for k in ("fx", "fy", "cx", "cy"):
        v = data[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise FlightFormatError(p, lines.get(k), f"{k} = {v!r}: expected a finite number (px)")
        if k in ("fx", "fy") and v <= 0:
            raise FlightFormatError(p, lines.get(k), f"{k} = {v!r}: focal length must be > 0 px")
        kw[k] = float(v)
    for k, n, what in (("dist", 5, "[k1, k2, p1, p2, k3]"), ("mount", 3, "[roll, pitch, yaw] in degrees")):
        v = data.get(k, [0.0] * n)
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                           for x in v)):
            raise FlightFormatError(p, lines.get(k), f"{k} = {v!r}: expected {n} finite numbers {what}")
        kw[k] = tuple(float(x) for x in v)
    try:
        return Camera(**kw)
    except ValueError as e:
        raise FlightFormatError(p, None, str(e)) from None


def _csv_rows(p: Path, header_options: tuple[tuple[str, ...], ...]):
    """Yield (line_no, header, row) from a CSV file whose header is one of header_options."""
    with open(p, newline="", encoding="utf-8", errors="replace") as f:
        reader = csv.reader(f)
        header = None
        for row in reader:
            line = reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()) or row[0].lstrip().startswith("#"):
                continue
            row = [c.strip() for c in row]
            if header is None:
                if tuple(row) not in header_options:
                    raise FlightFormatError(p, line, f"header {','.join(row)!r}: expected one of "
                                            + " or ".join(repr(",".join(h)) for h in header_options))
                header = tuple(row)
                continue
            if len(row) != len(header):
                raise FlightFormatError(p, line, f"{len(row)} fields: expected {len(header)} "
                                        f"({','.join(header)})")
            yield line, header, row
        if header is None:
            raise FlightFormatError(p, None, "empty: expected a header "
                                    + " or ".join(repr(",".join(h)) for h in header_options))


def _number(p: Path, line: int, name: str, cell: str, allow_empty: bool = False) -> float:
    """A finite number; with ``allow_empty`` an empty cell or NaN is "no sample" (NaN), never inf."""
    if cell == "" and allow_empty:
        return math.nan
    try:
        v = float(cell)
    except ValueError:
        raise FlightFormatError(p, line, f"{name} = {cell!r} is not a number") from None
    if math.isnan(v) and allow_empty:
        return math.nan
    if not math.isfinite(v):
        raise FlightFormatError(p, line, f"{name} = {cell!r}: expected a finite number"
                                + (" (or an empty cell for no sample)" if allow_empty else ""))
    return v


def _read_frames(root: Path):
    p = root / "frames.csv"
    if not p.is_file():
        raise FlightFormatError(p, None, "missing; expected frames.csv with header 't,file' "
                                "(image files) or 't,index' (frames of a video file)")
    times, files, indices = [], [], []
    header = None
    for line, header, row in _csv_rows(p, (("t", "file"), ("t", "index"))):
        times.append(_number(p, line, "t", row[0]))
        if header[1] == "file":
            f = root / row[1]
            if f.suffix.lower() not in IMAGE_SUFFIXES:
                raise FlightFormatError(p, line, f"file {row[1]!r}: expected a PNG or JPG image")
            if not f.is_file():
                raise FlightFormatError(p, line, f"file {row[1]!r} does not exist in {root}")
            files.append(f)
        else:
            try:
                idx = int(row[1])
            except ValueError:
                raise FlightFormatError(p, line, f"index {row[1]!r}: expected a whole frame number") from None
            if idx < 0:
                raise FlightFormatError(p, line, f"index {idx}: expected >= 0")
            indices.append(idx)
    if not times:
        raise FlightFormatError(p, None, "no frames (only a header)")
    video = None
    if header[1] == "index":
        vids = sorted(f for f in root.iterdir() if f.suffix.lower() in VIDEO_SUFFIXES)
        if len(vids) != 1:
            raise FlightFormatError(p, None, f"'t,index' needs exactly one video file "
                                    f"({', '.join(VIDEO_SUFFIXES)}) in {root}; found {len(vids)}")
        video = vids[0]
    return (np.asarray(times, float), files if header[1] == "file" else None, video,
            np.asarray(indices, int) if header[1] == "index" else None)


def _read_telemetry(root: Path) -> Telemetry:
    p = root / "telemetry.csv"
    if p.is_file():
        return _read_telemetry_csv(p)
    tlogs = sorted(f for f in root.iterdir() if f.suffix.lower() == ".tlog")
    if len(tlogs) == 1:
        return read_tlog(tlogs[0])
    if len(tlogs) > 1:
        raise FlightFormatError(root, None, f"{len(tlogs)} .tlog files and no telemetry.csv: "
                                "expected exactly one telemetry source")
    raise FlightFormatError(p, None, "missing; expected telemetry.csv with header "
                            "'t,roll,pitch,yaw,altitude' or one MAVLink .tlog")


def _read_telemetry_csv(p: Path) -> Telemetry:
    rows = []
    last_t = -math.inf
    nan_cells = 0
    for line, _, row in _csv_rows(p, (TELEMETRY_COLUMNS,)):
        nan_cells += sum(1 for c in row[1:] if c.strip().lower() in ("nan", "+nan", "-nan"))
        t = _number(p, line, "t", row[0])
        if t < last_t:
            raise FlightFormatError(p, line, f"t = {t} goes back in time (previous row t = {last_t}); "
                                    "rows must be in time order")
        last_t = t
        r, pi, y, a = (_number(p, line, n, c, allow_empty=True)
                       for n, c in zip(TELEMETRY_COLUMNS[1:], row[1:]))
        att = [r, pi, y]
        if any(math.isnan(v) for v in att) and not all(math.isnan(v) for v in att):
            raise FlightFormatError(p, line, "roll, pitch and yaw must be given together "
                                    "(all three or none)")
        if not math.isnan(r) and (abs(r) > math.pi or abs(pi) > math.pi / 2 + 1e-9 or abs(y) > 2 * math.pi + 1e-9):
            raise FlightFormatError(p, line, f"attitude ({r}, {pi}, {y}) out of range: expected "
                                    "radians (|roll| <= pi, |pitch| <= pi/2, |yaw| <= 2 pi)")
        rows.append((t, r, pi, y, a))
    if not rows:
        raise FlightFormatError(p, None, "no samples (only a header)")
    a = np.asarray(rows, float)
    return Telemetry(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], source=str(p), nan_cells=nan_cells)


def read_tlog(p: str | os.PathLike) -> Telemetry:
    """Telemetry from a MAVLink .tlog: ATTITUDE, plus DISTANCE_SENSOR (cm) if present, else
    GLOBAL_POSITION_INT.relative_alt (mm). t = time_boot_ms / 1000 (the autopilot's boot clock:
    frames.csv times must be on the same clock)."""
    from pymavlink import mavutil
    p = Path(p)
    try:
        conn = mavutil.mavlink_connection(str(p), dialect="common", robust_parsing=True)
    except Exception as e:  # pragma: no cover - pymavlink raises many types
        raise FlightFormatError(p, None, f"cannot open MAVLink log: {e}") from None
    att, rng, rel = [], [], []
    try:
        while True:
            m = conn.recv_match(type=["ATTITUDE", "DISTANCE_SENSOR", "GLOBAL_POSITION_INT"])
            if m is None:
                break
            kind = m.get_type()
            if kind == "ATTITUDE":
                att.append((m.time_boot_ms / 1e3, m.roll, m.pitch, m.yaw))
            elif kind == "DISTANCE_SENSOR":
                # only downward sensors (orientation 25 = MAV_SENSOR_ROTATION_PITCH_270)
                if m.orientation == 25 and m.min_distance <= m.current_distance <= m.max_distance:
                    rng.append((m.time_boot_ms / 1e3, m.current_distance / 100.0))
            elif kind == "GLOBAL_POSITION_INT":
                rel.append((m.time_boot_ms / 1e3, m.relative_alt / 1000.0))
    finally:
        conn.close()
    if not att:
        raise FlightFormatError(p, None, "no ATTITUDE messages: the VO needs the attitude")
    alt = rng if rng else rel
    if not alt:
        raise FlightFormatError(p, None, "no altitude: expected DISTANCE_SENSOR (downward) or "
                                "GLOBAL_POSITION_INT messages")
    n_a, n_h = len(att), len(alt)
    t = np.array([a[0] for a in att] + [h[0] for h in alt])
    roll = np.concatenate([[a[1] for a in att], np.full(n_h, np.nan)])
    pitch = np.concatenate([[a[2] for a in att], np.full(n_h, np.nan)])
    yaw = np.concatenate([[a[3] for a in att], np.full(n_h, np.nan)])
    h = np.concatenate([np.full(n_a, np.nan), [x[1] for x in alt]])
    order = np.argsort(t, kind="stable")
    src = f"{p} (ATTITUDE + {'DISTANCE_SENSOR' if rng else 'GLOBAL_POSITION_INT.relative_alt'})"
    return Telemetry(t[order], roll[order], pitch[order], yaw[order], h[order], source=src)


def read_tum(p: str | os.PathLike) -> np.ndarray:
    """(M, 8) rows ``t x y z qx qy qz qw`` of a TUM trajectory file ('#' comments allowed)."""
    p = Path(p)
    rows = []
    with open(p, encoding="utf-8", errors="replace") as f:
        for line_no, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.replace(",", " ").split()
            if len(parts) != 8:
                raise FlightFormatError(p, line_no, f"{len(parts)} fields: expected 8 "
                                        "(t x y z qx qy qz qw)")
            try:
                vals = [float(x) for x in parts]
            except ValueError:
                raise FlightFormatError(p, line_no, f"not numbers: {s[:60]!r}") from None
            if not all(math.isfinite(v) for v in vals):
                raise FlightFormatError(p, line_no, "non-finite value: expected finite numbers")
            qn = math.sqrt(sum(v * v for v in vals[4:]))
            if abs(qn - 1.0) > 1e-3:
                raise FlightFormatError(p, line_no, f"quaternion norm {qn:.4f}: expected a unit "
                                        "quaternion qx qy qz qw")
            rows.append(vals)
    if not rows:
        raise FlightFormatError(p, None, "no poses")
    return np.asarray(rows, float)


def write_tum(path: str | os.PathLike, t, positions, quats) -> None:
    """Write a TUM file: t (N,) s, positions (N, 3) m, quats (N, 4) as qx qy qz qw."""
    t = np.asarray(t, float).reshape(-1)
    P = np.asarray(positions, float).reshape(-1, 3)
    Q = np.asarray(quats, float).reshape(-1, 4)
    if not (len(t) == len(P) == len(Q)):
        raise ValueError(f"write_tum: t ({len(t)}), positions ({len(P)}) and quats ({len(Q)}) "
                         "must have the same length")
    with open(path, "w") as f:
        f.write("# t x y z qx qy qz qw  (local NED, m; body FRD attitude, Hamilton, xyzw)\n")
        for ti, p, q in zip(t, P, Q):
            f.write(f"{ti:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                    f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def quat_xyzw_from_euler(roll, pitch, yaw) -> np.ndarray:
    """(…, 4) quaternions qx qy qz qw (TUM order) of R_nb = Rz(yaw) Ry(pitch) Rx(roll) (rad)."""
    return np.roll(quat_from_euler(roll, pitch, yaw), -1, axis=-1)


# --------------------------------------------------------------------------------------------
def check_flight_target(out_dir: str | os.PathLike, overwrite: bool = False) -> None:
    """FileExistsError if ``out_dir`` already holds a flight (frames.csv) and not ``overwrite``:
    what :class:`FlightWriter` refuses, for a caller to check before any costly work."""
    root = Path(out_dir)
    if (root / "frames.csv").exists() and not overwrite:
        raise FileExistsError(f"{root} already holds a flight (frames.csv); choose another "
                              "folder or pass overwrite=True")


class FlightWriter:
    """Write a flight folder incrementally (every row is flushed to disk as it comes, so a crash
    loses at most the current frame). Use as a context manager or call :meth:`close`.

    image_format: "png" (lossless) or "jpg" (``jpeg_quality`` 1..100). georef: written as
    georef.yaml (see :class:`Georef`).
    """

    def __init__(self, out_dir: str | os.PathLike, camera: Camera, image_format: str = "png",
                 jpeg_quality: int = 90, meta: dict | None = None, overwrite: bool = False,
                 georef: Georef | None = None):
        if image_format not in ("png", "jpg"):
            raise ValueError(f"FlightWriter: image_format = {image_format!r}; use 'png' or 'jpg'")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"FlightWriter: jpeg_quality = {jpeg_quality}; use 1..100")
        self.root = Path(out_dir)
        check_flight_target(self.root, overwrite)
        (self.root / "frames").mkdir(parents=True, exist_ok=True)
        if overwrite:
            for old in (self.root / "frames").glob("frame_*"):
                old.unlink()
        self.camera = camera
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self._write_camera()
        if meta:
            import yaml
            (self.root / "meta.yaml").write_text(yaml.safe_dump(_plain(meta), sort_keys=False))
        if georef is not None:
            import yaml
            (self.root / "georef.yaml").write_text(
                "# ground point below the camera at the first frame (deg WGS84) and the local\n"
                "# frame's x axis from true north (deg); see docs/flight-format.md\n"
                + yaml.safe_dump(georef.to_dict(), sort_keys=False))
        self._frames = open(self.root / "frames.csv", "w", newline="")
        self._frames.write("t,file\n")
        self._frames.flush()
        self._tel = open(self.root / "telemetry.csv", "w", newline="")
        self._tel.write("t,roll,pitch,yaw,altitude\n")
        self._tel.flush()
        self._gt = None
        self.n_frames = 0
        self._closed = False

    def _write_camera(self):
        c = self.camera
        lines = [
            "# camera intrinsics (px) and mount (deg, relative to the default nadir mount,",
            "# image top toward the nose); see docs/flight-format.md",
            f"width: {c.width}", f"height: {c.height}",
            f"fx: {c.fx!r}", f"fy: {c.fy!r}", f"cx: {c.cx!r}", f"cy: {c.cy!r}",
            f"dist: [{', '.join(repr(float(d)) for d in c.dist)}]",
            f"mount: [{', '.join(repr(float(m)) for m in c.mount)}]",
        ]
        (self.root / "camera.yaml").write_text("\n".join(lines) + "\n")

    def add_frame(self, t: float, image: np.ndarray, index: int | None = None) -> Path:
        """Store one gray uint8 image (H, W) taken at t seconds; returns its path. ``index``
        names the file (default: the count of frames added so far)."""
        import cv2
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim != 2:
            raise ValueError(f"FlightWriter.add_frame: expected a (H, W) uint8 gray image, got "
                             f"{img.dtype} {img.shape}")
        if img.shape != (self.camera.height, self.camera.width):
            raise ValueError(f"FlightWriter.add_frame: image is {img.shape[1]}x{img.shape[0]}, the "
                             f"camera is {self.camera.width}x{self.camera.height}")
        name = f"frames/frame_{self.n_frames if index is None else int(index):06d}.{self.image_format}"
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if self.image_format == "jpg" else \
            [cv2.IMWRITE_PNG_COMPRESSION, 1]
        if not cv2.imwrite(str(self.root / name), img, params):
            raise OSError(f"FlightWriter: could not write {self.root / name}")
        self._frames.write(f"{float(t):.6f},{name}\n")
        self._frames.flush()
        self.n_frames += 1
        return self.root / name

    def add_telemetry(self, t: float, roll=None, pitch=None, yaw=None, altitude=None) -> None:
        """One telemetry row; None/NaN leaves a cell empty (no sample of that quantity)."""
        def cell(v, fmt):
            return "" if v is None or not math.isfinite(float(v)) else format(float(v), fmt)
        att = [roll, pitch, yaw]
        if any(v is None for v in att) and not all(v is None for v in att):
            raise ValueError("FlightWriter.add_telemetry: give roll, pitch and yaw together or none")
        self._tel.write(f"{float(t):.6f},{cell(roll, '.8f')},{cell(pitch, '.8f')},"
                        f"{cell(yaw, '.8f')},{cell(altitude, '.4f')}\n")
        self._tel.flush()       # a process killed mid-flight leaves a readable folder

    def add_groundtruth(self, t: float, position_ned, quat_xyzw) -> None:
        """One ground-truth pose: position (3,) NED m, body attitude quaternion (4,) qx qy qz qw."""
        if self._gt is None:
            self._gt = open(self.root / "groundtruth.tum", "w")
            self._gt.write("# t x y z qx qy qz qw  (local NED, m; body FRD attitude, Hamilton, xyzw)\n")
        p = np.asarray(position_ned, float).reshape(3)
        q = np.asarray(quat_xyzw, float).reshape(4)
        q = q / np.linalg.norm(q)
        self._gt.write(f"{float(t):.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                       f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for f in (self._frames, self._tel, self._gt):
            if f is not None:
                f.close()

    def __enter__(self) -> "FlightWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _plain(v):
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    return v
