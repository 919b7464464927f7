"""Loader for the UTIAS Multi-Robot Cooperative Localization and Mapping data set (MR.CLAM).

Leung, Halpern, Barfoot, Liu, IJRR 30(8), 2011. One data set is a folder with

- ``Barcodes.dat``: ``subject barcode`` (subjects 1-5 robots, 6-20 landmarks),
- ``Landmark_Groundtruth.dat``: ``subject x y sd_x sd_y`` (m),
- ``RobotN_Odometry.dat``: ``t v omega`` (s Unix, m/s, rad/s; commanded, ~67 Hz),
- ``RobotN_Measurement.dat``: ``t barcode range bearing`` (s, -, m, rad),
- ``RobotN_Groundtruth.dat``: ``t x y theta`` (Vicon, ~60 Hz; may be missing),

each starting with ``#`` header lines. The landmarks are the subjects listed in
``Landmark_Groundtruth.dat``; every other subject of ``Barcodes.dat`` is a robot and must
have its odometry and measurement files (without ``Landmark_Groundtruth.dat``, the subjects
with a ``RobotN_*`` file are the robots). Measurement barcodes are translated to subjects; a
row whose barcode is a robot's is a robot-to-robot observation, one whose barcode is in no
list is a spurious detection: dropped and counted (``MrclamRobot.spurious``). A measurement
file with only its header is a robot that saw nothing (it still has its odometry).

Every problem raises :class:`MrclamError` (a ``ValueError``) naming the file and the line: a
missing robot file, a malformed row (wrong number of columns, a token that is not a number,
a non-finite value, time going backwards, a negative range), a truncated file, a subject or
barcode listed twice, a text that is not UTF-8, and a time stamp more than
``max_span_s`` (default one day) away from the data set's other time stamps (a corrupted
time would otherwise make the keyframe pipeline build 1e8 keyframes). This module is plain
NumPy, outside jit.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..io.errors import MrclamError

__all__ = ["MrclamRobot", "MrclamDataset", "MrclamError", "load_mrclam", "read_table",
           "default_data_root"]

MAX_SPAN_S = 86400.0  # a time stamp further than this from the data set's median is corrupt


class MrclamRobot(NamedTuple):
    """One robot's logs (times in seconds since ``MrclamDataset.t0``).

    Attributes:
        subject: robot subject number (1-based, as in the file names).
        barcode: the barcode other robots see on it.
        odometry: ``(K, 3)`` ``[t, v, omega]`` (s, m/s, rad/s).
        measurements: ``(L, 4)`` ``[t, subject, range, bearing]`` (s, -, m, rad), spurious
            rows removed; ``subject`` is a landmark's or another robot's.
        groundtruth: ``(G, 4)`` ``[t, x, y, theta]`` (s, m, m, rad), or ``None`` when the data
            set has no ground truth for this robot.
        spurious: number of measurement rows dropped for an unknown barcode.
        self_observations: rows dropped because the barcode is the robot's own.
    """

    subject: int
    barcode: int
    odometry: np.ndarray
    measurements: np.ndarray
    groundtruth: np.ndarray | None
    spurious: int
    self_observations: int


class MrclamDataset(NamedTuple):
    """A loaded MR.CLAM folder.

    Attributes:
        path: the folder.
        t0: Unix time (s) subtracted from every time stamp (earliest odometry time).
        robots: tuple of :class:`MrclamRobot` in subject order.
        landmark_subjects: ``(M,)`` subject numbers of the landmarks (sorted).
        landmark_truth: ``(M, 2)`` surveyed positions (m), NaN where not surveyed.
        landmark_sd: ``(M, 2)`` their standard deviations (m), NaN where not surveyed.
        barcodes: ``{subject: barcode}``.
    """

    path: Path
    t0: float
    robots: tuple
    landmark_subjects: np.ndarray
    landmark_truth: np.ndarray
    landmark_sd: np.ndarray
    barcodes: dict

    @property
    def robot_subjects(self) -> tuple:
        return tuple(r.subject for r in self.robots)

    @property
    def spurious(self) -> dict:
        """``{robot subject: dropped spurious measurement rows}``."""
        return {r.subject: r.spurious for r in self.robots}


def default_data_root() -> Path:
    """The folder holding the data sets (``mrclam/``, ``g2o/``, ...): ``$JAXSAM_DATA`` if set,
    else ``data`` in the current directory (the same for a source checkout and a wheel)."""
    env = os.environ.get("JAXSAM_DATA")
    return Path(env) if env else Path.cwd() / "data"


def read_table(path, ncols: int, *, time_column: int | None = 0, integer_columns=(),
               allow_empty: bool = False, with_lines: bool = False):
    """Read a whitespace-separated ``.dat`` table with ``ncols`` numeric columns.

    Lines starting with ``#`` and blank lines are skipped; a leading UTF-8 byte-order mark
    is dropped.

    Args:
        allow_empty: a file with no data rows gives a ``(0, ncols)`` table (else an error).
        with_lines: also return the 1-based line number of every row.

    Raises:
        MrclamError: ``"<file>:<line>: ..."`` for a row with the wrong number of columns, a
            token that is not a number, a non-finite value, a non-integer in an integer
            column, a time (``time_column``) smaller than the previous row's, a text that is
            not UTF-8, and (unless ``allow_empty``) a file with no data rows; a missing file.
    """
    from ..io.g2o import decode_text

    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise MrclamError(f"{path}: missing") from None
    except OSError as e:
        raise MrclamError(f"{path}: cannot be read ({e.strerror or e})") from None
    text = decode_text(raw, str(path), error=MrclamError)
    rows, linenos = [], []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        if len(tok) != ncols:
            raise MrclamError(f"{path}:{n}: expected {ncols} columns, got {len(tok)} "
                              f"(truncated or malformed row: {s[:60]!r})")
        rows.append(tok)
        linenos.append(n)
    if not rows:
        if allow_empty:
            a = np.zeros((0, ncols))
            return (a, np.zeros(0, int)) if with_lines else a
        raise MrclamError(f"{path}:{len(text.splitlines())}: no data rows (empty or truncated file)")
    try:
        a = np.array(rows, dtype=np.float64)
    except (ValueError, OverflowError):
        for tok, n in zip(rows, linenos):
            for t in tok:
                try:
                    float(t)
                except ValueError:
                    raise MrclamError(f"{path}:{n}: {t!r} is not a number") from None
        raise MrclamError(f"{path}: a value is not a number")  # pragma: no cover
    bad = ~np.isfinite(a).all(1)
    if bad.any():
        raise MrclamError(f"{path}:{linenos[int(np.argmax(bad))]}: non-finite value")
    for c in integer_columns:
        nonint = (a[:, c] != np.round(a[:, c])) | (np.abs(a[:, c]) > 2 ** 53)
        if nonint.any():
            i = int(np.argmax(nonint))
            raise MrclamError(f"{path}:{linenos[i]}: column {c + 1} must be an integer, "
                              f"got {rows[i][c]!r}")
    if time_column is not None and a.shape[0] > 1:
        back = np.diff(a[:, time_column]) < 0
        if back.any():
            i = int(np.argmax(back)) + 1
            raise MrclamError(f"{path}:{linenos[i]}: time {rows[i][time_column]} is earlier "
                              f"than the previous row's {rows[i - 1][time_column]}")
    return (a, np.asarray(linenos)) if with_lines else a


def _check_span(tables, max_span_s: float) -> None:
    """Every time stamp within ``max_span_s`` of the median of all files' median times."""
    times = [t for t in tables if len(t[1])]
    if not times:
        return
    ref = float(np.median([np.median(a[:, 0]) for _, a, _ in times]))
    for f, a, lines in times:
        off = np.abs(a[:, 0] - ref) > max_span_s
        if off.any():
            i = int(np.argmax(off))
            raise MrclamError(f"{f}:{int(lines[i])}: time {a[i, 0]:.17g} is {abs(a[i, 0] - ref):.3g} s "
                              f"from the data set's other time stamps (median {ref:.17g}); more "
                              f"than {max_span_s:g} s: a corrupted time stamp")


def load_mrclam(path, robots=None, *, max_span_s: float = MAX_SPAN_S) -> MrclamDataset:
    """Load an MR.CLAM data set folder (any of the nine, same format).

    Args:
        path: the ``MRCLAM_DatasetN`` folder.
        robots: subjects to load (default: every robot of the data set).
        max_span_s: a time stamp further than this (s) from the median of the files' median
            times is an error.

    Raises:
        MrclamError: no such folder, no ``Barcodes.dat``, no robot, a robot without its
            odometry or measurement file (naming it), a requested subject that is not a
            robot, a subject or barcode listed twice, or a malformed or truncated file
            (naming file and line).
    """
    path = Path(path)
    if not path.is_dir():
        raise MrclamError(f"MR.CLAM folder not found: {path}")
    bc_file = path / "Barcodes.dat"
    if not bc_file.exists():
        raise MrclamError(f"{bc_file}: missing (is {path} an MR.CLAM data set?)")
    bc, bc_lines = read_table(bc_file, 2, time_column=None, integer_columns=(0, 1), with_lines=True)
    bc = bc.astype(np.int64)
    for col, what in ((0, "subject"), (1, "barcode")):
        _, first, counts = np.unique(bc[:, col], return_index=True, return_counts=True)
        if (counts > 1).any():
            v = np.unique(bc[:, col])[counts > 1][0]
            rows = np.flatnonzero(bc[:, col] == v)
            raise MrclamError(f"{bc_file}:{int(bc_lines[rows[1]])}: {what} {int(v)} listed twice "
                              f"(first on line {int(bc_lines[rows[0]])})")
    barcodes = {int(s): int(b) for s, b in bc}
    by_barcode = {b: s for s, b in barcodes.items()}

    lm_file = path / "Landmark_Groundtruth.dat"
    lm = read_table(lm_file, 5, time_column=None, integer_columns=(0,)) if lm_file.exists() else None
    has_files = {s for s in barcodes if any((path / f"Robot{s}_{k}.dat").exists()
                                            for k in ("Odometry", "Measurement", "Groundtruth"))}
    if lm is not None:
        listed = set(lm[:, 0].astype(int).tolist())
        both = sorted(listed & has_files)
        if both:
            raise MrclamError(f"{lm_file}: subject {both[0]} is listed as a landmark but has "
                              f"Robot{both[0]}_* files")
        all_robots = sorted(s for s in barcodes if s not in listed)
    else:
        all_robots = sorted(has_files)
    for s in all_robots:  # every robot's files, named when missing
        for kind in ("Odometry", "Measurement"):
            f = path / f"Robot{s}_{kind}.dat"
            if not f.exists():
                why = ("" if lm is None else f" (subject {s} is in {bc_file.name} but not in "
                       f"{lm_file.name}, so it is a robot)")
                raise MrclamError(f"{f}: missing{why}")
    if robots is None:
        robots = all_robots
    robots = [int(r) for r in robots]
    if not robots:
        raise MrclamError(f"{path}: no robot (no RobotN_Odometry.dat file)")
    if len(set(robots)) != len(robots):
        raise MrclamError(f"robots {robots}: a subject is listed twice")
    for r in robots:
        if r not in barcodes:
            raise MrclamError(f"{bc_file}: robot {r} has no barcode")
        if r not in all_robots:
            raise MrclamError(f"{path}: subject {r} is a landmark, not a robot "
                              f"(robots: {', '.join(map(str, all_robots))})")
    landmark_subjects = np.array(sorted(s for s in barcodes if s not in all_robots), dtype=int)

    lm_truth = np.full((landmark_subjects.size, 2), np.nan)
    lm_sd = np.full((landmark_subjects.size, 2), np.nan)
    if lm is not None:
        index = {int(s): i for i, s in enumerate(landmark_subjects)}
        for row in lm:
            i = index.get(int(row[0]))
            if i is not None:
                lm_truth[i] = row[1:3]
                lm_sd[i] = row[3:5]

    raw, tables = [], []
    for r in robots:
        odo_file = path / f"Robot{r}_Odometry.dat"
        meas_file = path / f"Robot{r}_Measurement.dat"
        gt_file = path / f"Robot{r}_Groundtruth.dat"
        odo, lo = read_table(odo_file, 3, with_lines=True)
        meas, lmn = read_table(meas_file, 4, integer_columns=(1,), allow_empty=True, with_lines=True)
        neg = meas[:, 2] < 0
        if neg.any():
            raise MrclamError(f"{meas_file}:{int(lmn[np.argmax(neg)])}: negative range "
                              f"{meas[np.argmax(neg), 2]}")
        gt, lg = read_table(gt_file, 4, with_lines=True) if gt_file.exists() else (None, None)
        tables += [(odo_file, odo, lo), (meas_file, meas, lmn)]
        if gt is not None:
            tables.append((gt_file, gt, lg))
        raw.append((r, odo, meas, gt))
    _check_span(tables, max_span_s)
    t0 = float(min(o[:, 0].min() for _, o, _, _ in raw))

    out = []
    known = set(landmark_subjects.tolist()) | set(all_robots)
    for r, odo, meas, gt in raw:
        subj = np.array([by_barcode.get(int(b), -1) for b in meas[:, 1]], dtype=int)
        valid = np.isin(subj, list(known))
        own = subj == r
        spurious = int((~valid).sum())
        keep = valid & ~own
        m = meas[keep].copy()
        m[:, 1] = subj[keep]
        m[:, 0] -= t0
        odo = odo.copy()
        odo[:, 0] -= t0
        if gt is not None:
            gt = gt.copy()
            gt[:, 0] -= t0
        out.append(MrclamRobot(r, barcodes[r], odo, m, gt, spurious, int(own.sum())))
    return MrclamDataset(path, t0, tuple(out), landmark_subjects, lm_truth, lm_sd, barcodes)
