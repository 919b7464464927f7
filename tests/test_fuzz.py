"""Fuzzing the g2o reader and the MR.CLAM loader (issue 16): hostile bytes may only ever
raise the named error types (:class:`jaxsam.io.G2oError`, :class:`jaxsam.io.MrclamError`).

100 examples per test in the fast set, 1000 in the slow set (``-m slow``).
"""

from __future__ import annotations

import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is in the test extra")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from jaxsam.io import G2oError, MrclamError, parse_g2o, read_g2o  # noqa: E402
from jaxsam.io.mrclam import load_mrclam  # noqa: E402

SEED = """\
VERTEX_SE2 0 0.0 0.0 0.0
VERTEX_SE2 1 1.0 0.1 0.2
VERTEX_SE2 2 2.0 0.3 0.5
VERTEX_XY 10 1.5 1.0
EDGE_SE2 0 1 1.0 0.0 0.1 100 0 0 100 0 400
EDGE_SE2 1 2 1.0 0.2 0.3 100 0 0 100 0 400
EDGE_SE2 0 2 2.0 0.3 0.5 50 0 0 50 0 200
EDGE_SE2_XY 1 10 0.5 0.9 100 0 100
EDGE_PRIOR_SE2 0 0 0 0 1000 0 0 1000 0 1000
FIX 0
# a comment
""".encode()

TOKENS = [b"VERTEX_SE2", b"VERTEX_XY", b"EDGE_SE2", b"EDGE_SE2_XY", b"EDGE_PRIOR_SE2", b"FIX",
          b"#", b"0", b"1", b"-1", b"2", b"10", b"1e308", b"1e999", b"nan", b"inf", b"-0",
          b"99999999999999999999", b"0x10", b"1.5", b"\xef\xbb\xbf", b"\xe9", b"\x00", b"\t",
          b" ", b"\n", b"\r\n", b"\xff\xfe", b"\xc3\xa9", b"+", b"e", b"."]


def _mutate(data: bytes, edits) -> bytes:
    """Apply (kind, position, token) edits: insert, delete a span, replace a span."""
    b = bytearray(data)
    for kind, pos, tok, span in edits:
        p = pos % (len(b) + 1)
        if kind == 0:
            b[p:p] = tok
        elif kind == 1:
            del b[p:p + span]
        else:
            b[p:p + span] = tok
    return bytes(b)


EDITS = st.lists(st.tuples(st.integers(0, 2), st.integers(0, 10 ** 6), st.sampled_from(TOKENS),
                           st.integers(1, 12)), min_size=1, max_size=8)
ANY_BYTES = st.binary(max_size=400)


def _read_g2o_bytes(data: bytes):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fuzz.g2o"
        p.write_bytes(data)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                g = read_g2o(p)
            except G2oError as e:
                assert str(p) in str(e)  # the message names the file
                return None
    # what was read is well formed
    assert np.all(np.isfinite(np.asarray(g.values.poses)))
    assert np.all(np.isfinite(np.asarray(g.values.points)))
    return g


def _g2o_case(edits, raw):
    _read_g2o_bytes(_mutate(SEED, edits))
    _read_g2o_bytes(raw)


def _fuzz(n):
    return settings(max_examples=n, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@_fuzz(100)
@given(EDITS, ANY_BYTES)
def test_fuzz_g2o_reader(edits, raw):
    _g2o_case(edits, raw)


@pytest.mark.slow
@_fuzz(1000)
@given(EDITS, ANY_BYTES)
def test_fuzz_g2o_reader_slow(edits, raw):
    _g2o_case(edits, raw)


def test_g2o_bom_same_answer_and_encodings(tmp_path):
    ref = parse_g2o(SEED.decode(), name="x")
    p = tmp_path / "bom.g2o"
    p.write_bytes(b"\xef\xbb\xbf" + SEED)
    g = read_g2o(p)
    np.testing.assert_array_equal(np.asarray(g.values.poses), np.asarray(ref.values.poses))
    assert [x.size for x in g.problem.groups] == [x.size for x in ref.problem.groups]
    p.write_bytes(SEED.replace(b"# a comment", b"# caf\xe9"))
    with pytest.raises(G2oError, match=rf"{p}:11: not UTF-8 text \(byte 0xe9"):
        read_g2o(p)
    p.write_bytes(b"\x7fELF\x02\x01\x01\x00\x00")
    with pytest.raises(G2oError, match=rf"{p}:1: a NUL byte"):
        read_g2o(p)


# --------------------------------------------------------------------------- MR.CLAM

FILES = ["Barcodes.dat", "Landmark_Groundtruth.dat", "Robot1_Odometry.dat",
         "Robot1_Measurement.dat", "Robot1_Groundtruth.dat", "Robot2_Odometry.dat",
         "Robot2_Measurement.dat", "Robot2_Groundtruth.dat"]
HEADER = b"# MR.CLAM fuzz\n# a\n# b\n# c\n"


def _seed_folder(d: Path) -> None:
    (d / "Barcodes.dat").write_bytes(HEADER + b" 1 \t 5 \n 2 \t 14 \n 6 \t 63 \n 7 \t 81 \n")
    (d / "Landmark_Groundtruth.dat").write_bytes(HEADER + b" 6 1.0 2.0 0.001 0.001 \n 7 -1.0 0.5 0.001 0.001 \n")
    for r in (1, 2):
        t0 = 1248444175.0 + 0.01 * r
        odo = b"".join(b"%.3f \t %.3f \t %.3f \n" % (t0 + 0.5 * k, 0.1, 0.05 * r) for k in range(12))
        meas = b"".join(b"%.3f \t %d \t %.3f \t %.3f \n" % (t0 + 0.5 * k + 0.2, (63, 81, 14 if r == 1 else 5)[k % 3],
                                                            1.5, 0.1 * k) for k in range(10))
        gt = b"".join(b"%.3f \t %.3f \t %.3f \t %.3f \n" % (t0 + 0.4 * k, 0.04 * k, 0.0, 0.0) for k in range(15))
        (d / f"Robot{r}_Odometry.dat").write_bytes(HEADER + odo)
        (d / f"Robot{r}_Measurement.dat").write_bytes(HEADER + meas)
        (d / f"Robot{r}_Groundtruth.dat").write_bytes(HEADER + gt)


@pytest.fixture(scope="module")
def seed_folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("mrclam_seed")
    _seed_folder(d)
    ds = load_mrclam(d)  # the seed itself is valid
    assert ds.robot_subjects == (1, 2) and list(ds.landmark_subjects) == [6, 7]
    return d


FOLDER_EDITS = st.lists(st.tuples(st.sampled_from(FILES), st.one_of(
    st.tuples(st.just("edit"), EDITS), st.just(("delete", None)), st.just(("empty", None)),
    st.just(("header", None)))), min_size=1, max_size=3)


def _mrclam_case(seed_folder, changes):
    with tempfile.TemporaryDirectory() as t:
        d = Path(t) / "MRCLAM_Fuzz"
        shutil.copytree(seed_folder, d)
        for name, (kind, edits) in changes:
            f = d / name
            if not f.exists():
                continue
            if kind == "delete":
                f.unlink()
            elif kind == "empty":
                f.write_bytes(b"")
            elif kind == "header":
                f.write_bytes(HEADER)
            else:
                f.write_bytes(_mutate(f.read_bytes(), edits))
        try:
            ds = load_mrclam(d)
        except MrclamError as e:
            assert str(d) in str(e)  # the message names the file (or the folder)
            return
        for r in ds.robots:  # what loads is consistent
            assert np.all(np.diff(r.odometry[:, 0]) >= 0) and np.isfinite(r.odometry).all()
            assert abs(r.odometry[0, 0]) < 86400 * 2
            assert set(r.measurements[:, 1].astype(int)) <= set(ds.barcodes)


@_fuzz(100)
@given(FOLDER_EDITS)
def test_fuzz_mrclam_loader(seed_folder, changes):
    _mrclam_case(seed_folder, changes)


@pytest.mark.slow
@_fuzz(1000)
@given(FOLDER_EDITS)
def test_fuzz_mrclam_loader_slow(seed_folder, changes):
    _mrclam_case(seed_folder, changes)
