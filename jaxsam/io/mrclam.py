"""Loader for the UTIAS Multi-Robot Cooperative Localization and Mapping data set (MR.CLAM).

Leung, Halpern, Barfoot, Liu, IJRR 30(8), 2011. One data set is a folder with

- ``Barcodes.dat``: ``subject barcode`` (subjects 1-5 robots, 6-20 landmarks),
- ``Landmark_Groundtruth.dat``: ``subject x y sd_x sd_y`` (m),
- ``RobotN_Odometry.dat``: ``t v omega`` (s Unix, m/s, rad/s; commanded, ~67 Hz),
- ``RobotN_Measurement.dat``: ``t barcode range bearing`` (s, -, m, rad),
- ``RobotN_Groundtruth.dat``: ``t x y theta`` (Vicon, ~60 Hz; may be missing),

each starting with ``#`` header lines. The robots are the subjects ``N`` that have a
``RobotN_Odometry.dat``. Measurement barcodes are translated to subjects; a row whose
barcode is a robot's is a robot-to-robot observation, one whose barcode is in no list is a
spurious detection: dropped and counted (``MrclamRobot.spurious``).

Every malformed row (wrong number of columns, a token that is not a number, a non-finite
value, time going backwards, a negative range) and every truncated file (no data rows, last
row cut short) raises ``ValueError`` naming the file and the line. This module is plain
NumPy, outside jit.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["MrclamRobot", "MrclamDataset", "load_mrclam", "read_table", "default_data_root"]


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
    """``$JAXSAM_DATA`` if set, else ``shared/data`` beside the repository (``../shared/data``)."""
    env = os.environ.get("JAXSAM_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data"


def read_table(path, ncols: int, *, time_column: int | None = 0, integer_columns=()) -> np.ndarray:
    """Read a whitespace-separated ``.dat`` table with ``ncols`` numeric columns.

    Lines starting with ``#`` and blank lines are skipped.

    Raises:
        ValueError: ``"<file>:<line>: ..."`` for a row with the wrong number of columns, a
            token that is not a number, a non-finite value, a non-integer in an integer
            column, or a time (``time_column``) smaller than the previous row's; and for a
            file with no data rows.
        FileNotFoundError: the file does not exist.
    """
    path = Path(path)
    text = path.read_text()
    rows, linenos = [], []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.split()
        if len(tok) != ncols:
            raise ValueError(f"{path}:{n}: expected {ncols} columns, got {len(tok)} "
                             f"(truncated or malformed row: {s[:60]!r})")
        rows.append(tok)
        linenos.append(n)
    if not rows:
        raise ValueError(f"{path}:{len(text.splitlines())}: no data rows (empty or truncated file)")
    try:
        a = np.array(rows, dtype=np.float64)
    except ValueError:
        for tok, n in zip(rows, linenos):
            for t in tok:
                try:
                    float(t)
                except ValueError:
                    raise ValueError(f"{path}:{n}: {t!r} is not a number") from None
        raise  # pragma: no cover
    bad = ~np.isfinite(a).all(1)
    if bad.any():
        raise ValueError(f"{path}:{linenos[int(np.argmax(bad))]}: non-finite value")
    for c in integer_columns:
        nonint = a[:, c] != np.round(a[:, c])
        if nonint.any():
            i = int(np.argmax(nonint))
            raise ValueError(f"{path}:{linenos[i]}: column {c + 1} must be an integer, got {rows[i][c]!r}")
    if time_column is not None and a.shape[0] > 1:
        back = np.diff(a[:, time_column]) < 0
        if back.any():
            i = int(np.argmax(back)) + 1
            raise ValueError(f"{path}:{linenos[i]}: time {rows[i][time_column]} is earlier than "
                             f"the previous row's {rows[i - 1][time_column]}")
    return a


def load_mrclam(path, robots=None) -> MrclamDataset:
    """Load an MR.CLAM data set folder (any of the nine, same format).

    Args:
        path: the ``MRCLAM_DatasetN`` folder.
        robots: subjects to load (default: every ``RobotN_Odometry.dat`` present).

    Raises:
        FileNotFoundError: no such folder, no ``Barcodes.dat``, no robot, or a robot without
            its measurement file.
        ValueError: a malformed or truncated file (naming file and line), a robot without a
            barcode, or duplicate subjects in ``Barcodes.dat``.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"MR.CLAM folder not found: {path}")
    bc_file = path / "Barcodes.dat"
    if not bc_file.exists():
        raise FileNotFoundError(f"{bc_file}: missing (is {path} an MR.CLAM data set?)")
    bc = read_table(bc_file, 2, time_column=None, integer_columns=(0, 1)).astype(int)
    subjects, counts = np.unique(bc[:, 0], return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"{bc_file}: subject {int(subjects[counts > 1][0])} listed twice")
    barcodes = {int(s): int(b) for s, b in bc}
    by_barcode = {b: s for s, b in barcodes.items()}

    if robots is None:
        robots = sorted(int(p.name[5:-13]) for p in path.glob("Robot*_Odometry.dat")
                        if p.name[5:-13].isdigit())
    robots = [int(r) for r in robots]
    if not robots:
        raise FileNotFoundError(f"{path}: no RobotN_Odometry.dat file")
    for r in robots:
        if r not in barcodes:
            raise ValueError(f"{bc_file}: robot {r} has no barcode")
    all_robots = {s for s in barcodes if _is_robot_file(path, s)} | set(robots)
    landmark_subjects = np.array(sorted(s for s in barcodes if s not in all_robots), dtype=int)

    lm_truth = np.full((landmark_subjects.size, 2), np.nan)
    lm_sd = np.full((landmark_subjects.size, 2), np.nan)
    lm_file = path / "Landmark_Groundtruth.dat"
    if lm_file.exists():
        lm = read_table(lm_file, 5, time_column=None, integer_columns=(0,))
        index = {int(s): i for i, s in enumerate(landmark_subjects)}
        for row in lm:
            i = index.get(int(row[0]))
            if i is not None:
                lm_truth[i] = row[1:3]
                lm_sd[i] = row[3:5]

    raw = []
    for r in robots:
        odo_file = path / f"Robot{r}_Odometry.dat"
        meas_file = path / f"Robot{r}_Measurement.dat"
        gt_file = path / f"Robot{r}_Groundtruth.dat"
        if not meas_file.exists():
            raise FileNotFoundError(f"{meas_file}: missing")
        odo = read_table(odo_file, 3)
        meas = read_table(meas_file, 4, integer_columns=(1,))
        neg = meas[:, 2] < 0
        if neg.any():
            raise ValueError(f"{meas_file}: negative range {meas[np.argmax(neg), 2]} "
                             f"(data row {int(np.argmax(neg)) + 1})")
        gt = read_table(gt_file, 4) if gt_file.exists() else None
        raw.append((r, odo, meas, gt))
    t0 = float(min(o[:, 0].min() for _, o, _, _ in raw))

    out = []
    known = set(landmark_subjects.tolist()) | all_robots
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


def _is_robot_file(path: Path, subject: int) -> bool:
    """A subject with an odometry file is a robot even when not requested."""
    return (path / f"Robot{subject}_Odometry.dat").exists()
