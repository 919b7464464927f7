"""The traversability experiment end to end with tiny settings."""

import json

import pytest

pytest.importorskip("jaxsam.simulation.vertical")

from jaxsam.cli import main  # noqa: E402

KEYS = ("obstacle_precision", "obstacle_recall", "traversable_accuracy",
        "shared_map_cell_agreement", "scans_per_s")


def test_traversability_command_is_registered(capsys):
    with pytest.raises(SystemExit) as e:
        main(["traversability", "--help"])
    assert e.value.code == 0
    assert "--scenario" in capsys.readouterr().out


@pytest.mark.slow  # ~36 s of CPU, mostly compiling the vertical EKF and the grid pipeline
def test_traversability_command_writes_metrics_and_maps(tmp_path):
    out = tmp_path / "trav"
    rc = main(["traversability", "--out", str(out), "--duration", "7", "--dt", "0.1",
               "--beams", "61", "--bench-batch", "64"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    for k in KEYS:
        assert k in m, k
    for k in KEYS[:4]:
        assert m[k] is None or 0.0 <= m[k] <= 1.0, (k, m[k])
    assert m["scans_per_s"] > 0
    assert set(m["pose_sources"]) == {"ekf", "flat", "imu", "truth"}
    for png in ("maps.png", "shared_map.png", "z_layer.png"):
        assert (out / png).stat().st_size > 10_000
