import json

from jaxsam.cli import main


def test_demo_cli_writes_figures_and_metrics(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "30", "--seed", "2", "--seeds", "2"]) == 0
    env = json.loads((out / "metrics.json").read_text())
    # the one envelope of every command
    assert set(env) == {"jaxsam_version", "command", "args", "metrics", "timings"}
    assert env["command"] == "demo" and env["args"]["steps"] == 30 and env["args"]["seed"] == 2
    import jaxsam
    assert env["jaxsam_version"] == jaxsam.__version__
    assert {"run_s", "wall_s"} <= set(env["timings"]) <= {"compile_s", "run_s", "wall_s"}
    assert env["timings"]["wall_s"] > env["timings"]["run_s"]
    m = env["metrics"]
    for k in ("pose_rmse_P_alone", "pose_rmse_Q_alone", "pose_rmse_P_joint", "pose_rmse_Q_joint",
              "landmark_rmse_joint", "final_chi2", "dof"):
        assert k in m, k
    # with this noise a correct solve stays at a few centimetres; a broken one would not
    assert 0 < m["pose_rmse_P_joint"] < 0.3 and 0 < m["landmark_rmse_joint"] < 0.3
    assert m["converged"] and m["dof"] > 0 and m["final_chi2"] < 3 * m["dof"]
    # issue 19: per-seed table, chi2/dof and its band, chi2 per factor kind
    assert [r["seed"] for r in m["per_seed"]] == [2, 3] and m["slip_vehicle"] == "P"
    for k in ("pose_rmse_P_alone", "pose_rmse_Q_joint", "chi2_per_dof"):
        assert abs(m[k] - sum(r[k] for r in m["per_seed"]) / 2) < 1e-12, k
    lo, hi = m["chi2_per_dof_bounds"]
    assert 0.8 < lo < 1.0 < hi < 1.2
    kinds = m["chi2_by_kind"]
    assert set(kinds) == {"motion", "landmarks_P", "landmarks_Q", "rendezvous"}
    # the per-kind sums add up to the solver's own cost (computed independently)
    total = sum(k["chi2"] for k in kinds.values())
    assert abs(total - sum(r["chi2"] for r in m["per_seed"])) < 1e-6 * total
    for f in ("maps.png", "pose_errors.png"):
        assert (out / f).stat().st_size > 10_000
    assert not list(out.glob(".*tmp*"))  # nothing half-written left behind


def test_cli_help_lists_commands(capsys):
    assert main([]) == 0
    text = capsys.readouterr().out
    assert "demo" in text and "solve" in text
