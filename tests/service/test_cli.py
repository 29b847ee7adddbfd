"""Tier 5, CLI: ``diffreg register`` runs the same pipeline in-process and writes the /register document."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from service.cli import main
from tests.conftest import ROOT
from tests.service.test_api import ply_bytes


def write_pair(tmp_path, golden_dir):
    case = np.load(golden_dir / "case_000.npz")
    (tmp_path / "s.ply").write_bytes(ply_bytes(case["src"]))
    (tmp_path / "t.ply").write_bytes(ply_bytes(case["ref"]))
    return tmp_path / "s.ply", tmp_path / "t.ply"


def test_cli_register_writes_the_http_document(tmp_path, golden_dir, capsys):
    s, t = write_pair(tmp_path, golden_dir)
    out = tmp_path / "r.json"
    rc = main(["--model-dir", str(golden_dir), "--threads", "1", "register", str(s), str(t), "--out", str(out),
               "--hypotheses", "2", "--num-steps", "3", "--seed", "5"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert np.array(doc["transformation"]).shape == (4, 4) and len(doc["hypotheses"]) == 2
    assert doc["num_steps"] == 3 and doc["seed"] == 5 and doc["request_id"].startswith("cli-")
    assert "register" in capsys.readouterr().err          # the progress bar went to stderr


def test_cli_matches_the_pipeline(tmp_path, golden_dir, capsys):
    from service.pipeline import RegistrationPipeline
    from service.pipeline.parse import parse_cloud
    s, t = write_pair(tmp_path, golden_dir)
    rc = main(["--model-dir", str(golden_dir), "register", str(s), str(t), "--quiet", "--seed", "2"])
    doc = json.loads(capsys.readouterr().out)
    p = RegistrationPipeline.load(golden_dir, threads=1)
    want = p.register(parse_cloud(s.read_bytes(), "s.ply"), parse_cloud(t.read_bytes(), "t.ply"), seed=2)
    assert rc == 0
    np.testing.assert_allclose(doc["transformation"], want.transformation, atol=1e-9)


def test_cli_bad_input_exit_2(tmp_path, golden_dir, capsys):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    assert main(["--model-dir", str(golden_dir), "register", str(bad), str(bad)]) == 2
    assert "source" in capsys.readouterr().err
    assert main(["--model-dir", str(golden_dir), "register", str(tmp_path / "nope.ply"), str(bad)]) == 2


def test_cli_budget_is_the_servers(tmp_path, golden_dir, monkeypatch):
    """A --hypotheses K is kept (no escalation), none given escalates to DIFFREG_ESCALATE_HYPOTHESES: as POST
    /register decides it (routes._budget), not the pipeline's own defaults."""
    from service.pipeline import RegistrationPipeline
    from service.settings import Settings
    seen = []
    real = RegistrationPipeline.register

    def spy(self, *a, **kw):
        seen.append((kw["num_hypotheses"], kw["escalate_to"]))
        return real(self, *a, **kw)
    monkeypatch.setattr(RegistrationPipeline, "register", spy)
    monkeypatch.setenv("DIFFREG_ESCALATE_HYPOTHESES", "6")
    s, t = write_pair(tmp_path, golden_dir)
    base = ["--model-dir", str(golden_dir), "register", str(s), str(t), "--quiet", "--out", str(tmp_path / "r.json")]
    assert main(base + ["--hypotheses", "2"]) == 0
    assert main(base) == 0
    assert seen == [(2, None), (Settings().default_hypotheses, 6)]


def test_cli_pipeline_switches_are_the_servers(golden_dir, monkeypatch):
    """DIFFREG_ONE_SHOT and DIFFREG_SECOND_LOOK reach the CLI's pipeline as they reach the server's (lifespan)."""
    from service.cli import _load
    monkeypatch.setenv("DIFFREG_ONE_SHOT", "escalation")
    monkeypatch.setenv("DIFFREG_SECOND_LOOK", "swap")
    p = _load(str(golden_dir), 1)
    assert (p.one_shot, p.second_look) == ("escalation", "swap")
    monkeypatch.delenv("DIFFREG_ONE_SHOT")
    monkeypatch.delenv("DIFFREG_SECOND_LOOK")
    p = _load(str(golden_dir), 1)
    assert (p.one_shot, p.second_look) == (None, None)


def test_cli_cloud_modes_bad_input_exit_2(tmp_path, golden_dir, capsys):
    s, t = write_pair(tmp_path, golden_dir)
    line = tmp_path / "line.xyz"
    line.write_text("\n".join(f"{i * 0.01} 0 0" for i in range(500)))
    base = ["--model-dir", str(golden_dir), "register", str(s), str(t), "--quiet"]
    cases = [(["--hypotheses", "0"], "num_hypotheses"),
             (["--hypotheses", "99"], "num_hypotheses"),
             (["--num-steps", "0"], "num_steps"),
             (["--voxel-size", "7"], "voxel_size"),
             (["--depth", str(t)], "--depth"),                                # image_to_cloud only
             (["--intrinsics", '{"fx": 1, "fy": 1, "cx": 1, "cy": 1}'], "intrinsics"),
             (["--depth-scale", "1000"], "depth_scale"),
             (["--mode", "nonrigid", "--hypotheses", "3"], "num_hypotheses"),   # rigid-only options
             (["--mode", "nonrigid", "--return-steps"], "return_steps"),
             (["--mode", "nonrigid", "--no-refine"], "refine")]
    for extra, msg in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, (extra, err)
    assert main(["--model-dir", str(golden_dir), "register", str(line), str(t), "--quiet"]) == 2
    assert "source" in capsys.readouterr().err                            # colinear: as the server's 422


def test_cli_bad_model_dir_exit_3(tmp_path, capsys):
    s = tmp_path / "s.xyz"
    s.write_text("\n".join(f"{i % 10} {i // 10 % 10} {i // 100}" for i in range(500)))
    assert main(["--model-dir", str(tmp_path), "register", str(s), str(s)]) == 3
    assert "model" in capsys.readouterr().err


def test_cli_entry_point_runs_as_module(golden_dir):
    r = subprocess.run([sys.executable, "-m", "service.cli", "--model-dir", str(golden_dir), "models"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["model_name"] == "diffreg-pc2pc-tiny"


# ------------------------------------------------------------------ --mode image_to_cloud (SOURCE image, TARGET cloud)

def _i2c_files(tmp_path):
    from models.data.rgbd import TEST_SEEDS, make_rgbd_sample
    from tests.service.test_image_to_cloud import intrinsics_of, png
    s = make_rgbd_sample(TEST_SEEDS[0], 160, 120)
    (tmp_path / "rgb.png").write_bytes(png(s.image))
    (tmp_path / "depth.png").write_bytes(png(s.depth))
    (tmp_path / "cloud.ply").write_bytes(ply_bytes(s.cloud))
    return s, intrinsics_of(s)


def test_cli_image_to_cloud_rgbd_matches_the_http_answer(tmp_path, golden_dir, capsys, monkeypatch):
    from tests.conftest import make_client
    from tests.service.test_image_to_cloud import post
    monkeypatch.setenv("DIFFREG_I2C_MODEL_DIR", "none")
    monkeypatch.setenv("DIFFREG_DEPTH_MODEL_DIR", "none")
    s, k = _i2c_files(tmp_path)
    out = tmp_path / "pose.json"
    rc = main(["--model-dir", str(golden_dir), "--threads", "1", "register", str(tmp_path / "rgb.png"),
               str(tmp_path / "cloud.ply"), "--mode", "image_to_cloud", "--intrinsics", k, "--depth",
               str(tmp_path / "depth.png"), "--depth-scale", "1000", "--hypotheses", "1", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads(out.read_text())
    assert doc["mode"] == "image_to_cloud" and doc["used_depth"] is True and doc["route"] == "rgbd"
    assert "route rgbd" in capsys.readouterr().err
    clients = make_client(golden_dir, min_points=10, ort_threads=1)
    try:
        body = post(next(clients), s, num_hypotheses=1).json()
    finally:
        clients.close()
    np.testing.assert_allclose(doc["transformation"], body["transformation"], atol=1e-9)


def test_cli_image_to_cloud_bad_input_exit_2(tmp_path, golden_dir, capsys, monkeypatch):
    monkeypatch.setenv("DIFFREG_I2C_MODEL_DIR", "none")
    monkeypatch.setenv("DIFFREG_DEPTH_MODEL_DIR", "none")
    _, k = _i2c_files(tmp_path)
    base = ["--model-dir", str(golden_dir), "register", str(tmp_path / "rgb.png"), str(tmp_path / "cloud.ply"),
            "--mode", "image_to_cloud", "--quiet"]
    cases = [([], "intrinsics"),                                            # no --intrinsics
             (["--intrinsics", "{fx: 1"], "not JSON"),
             (["--intrinsics", '{"fx": 100}'], "intrinsics"),               # fy, cx, cy missing
             (["--intrinsics", k, "--depth", str(tmp_path / "nope.png")], "depth: no such file"),
             (["--intrinsics", k, "--depth", str(tmp_path / "cloud.ply")], "depth"),   # not a PNG
             (["--intrinsics", k, "--depth-scale", "-1"], "depth_scale"),
             (["--intrinsics", k, "--return-steps"], "return_steps"),
             (["--intrinsics", k], "depth")]                                # RGB only, this server has no RGB model
    for extra, msg in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, (extra, err)
    (tmp_path / "rgb.png").write_bytes(b"not an image")
    assert main(base + ["--intrinsics", k]) == 2
    assert "image" in capsys.readouterr().err
