"""Training smoke test: the one-command trainer runs end to end on a tiny config and resumes."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
ROOT = Path(__file__).resolve().parents[2]


def test_tiny_training_runs_and_resumes(tmp_path: Path) -> None:
    base = [sys.executable, "-m", "models.train", "--tiny", "--name", f"smoke-{tmp_path.name}", "--scenes", "2",
            "--val-every", "1000", "--ckpt-every", "5", "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]
    subprocess.run(base + ["--steps", "6"], cwd=ROOT, check=True, capture_output=True, timeout=600)
    run = ROOT / "runs" / f"smoke-{tmp_path.name}"
    # the final checkpoint exists now: a second run refuses before any training unless told to replace it
    again = subprocess.run(base + ["--steps", "10", "--resume"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode != 0 and "--overwrite" in again.stderr
    subprocess.run(base + ["--steps", "10", "--resume", "--overwrite", "--version", "0.0.1"], cwd=ROOT, check=True,
                   capture_output=True, timeout=600)
    try:
        import torch
        ck = torch.load(tmp_path / "out" / "diffreg-pc2pc-tiny-0.0.1.pt", weights_only=False)   # named by --version
        assert ck["step"] == 10 and "optimizer" not in ck
        assert ck["config"]["model_name"] == "diffreg-pc2pc-tiny" and ck["config"]["version"] == "0.0.1"
        lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
        assert any("val" in x for x in lines)                                # validation ran at the last step
    finally:
        import shutil
        shutil.rmtree(run, ignore_errors=True)


def test_tiny_nonrigid_oriented_training_has_its_own_name(tmp_path: Path) -> None:
    """--tiny --variant nonrigid writes diffreg-nonrigid-tiny-*.pt (not the pc2pc name, so a tiny pc2pc checkpoint
    in the same --out does not block it) with the non-rigid settings, the requested feature set and --set values."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "diffreg-pc2pc-tiny-0.0.0.pt").write_bytes(b"not this one")
    name = f"smoke-nr-{tmp_path.name}"
    cmd = [sys.executable, "-m", "models.train", "--tiny", "--variant", "nonrigid", "--features", "oriented",
           "--name", name, "--scenes", "2", "--steps", "2", "--val-every", "1000", "--val-steps", "1",
           "--threads", "1", "--cache", str(tmp_path / "cache"), "--out", str(out), "--set", "backbone.hidden_dim=20"]
    try:
        subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=900)
        import torch
        ck = torch.load(out / "diffreg-nonrigid-tiny-0.0.0.pt", weights_only=False)
        c = ck["config"]
        assert c["model_name"] == "diffreg-nonrigid-tiny" and c["variant"] == "nonrigid" and ck["step"] == 2
        assert c["matching"]["noise"] == "deformable" and c["preprocess"]["features"] == "oriented"
        assert c["backbone"]["patch_feat_dim"] == 9 and c["backbone"]["rel_signed"]
        assert c["backbone"]["hidden_dim"] == 20                            # --set reached the saved config
        assert ck["model"]["backbone.encoder.local.0.weight"].shape[0] == 20   # and the model trained with it
        assert (tmp_path / "cache" / "deform-train-oriented").is_dir()
    finally:
        import shutil
        shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)


@pytest.mark.slow
def test_tiny_training_under_torchrun_ddp(tmp_path: Path) -> None:
    """torchrun with two gloo processes on CPU (slow: two interpreters with torch)."""
    name = f"ddp-{tmp_path.name}"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "models.train", "--tiny",
           "--name", name, "--steps", "4", "--scenes", "2", "--val-every", "1000", "--ckpt-every", "2",
           "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]
    try:
        subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=900)
        assert (tmp_path / "out" / "diffreg-pc2pc-tiny-0.0.0.pt").exists()
    finally:
        import shutil
        shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)


def test_tiny_depth_training_runs_resumes_and_exports(tmp_path: Path) -> None:
    """models.train_depth on a tiny net (2 rooms), resumed, then export/export_depth.py on its checkpoint."""
    name = f"smoke-depth-{tmp_path.name}"
    base = [sys.executable, "-m", "models.train_depth", "--tiny", "--name", name, "--rooms", "2", "--views", "2",
            "--val-rooms", "2", "--batch", "2", "--ckpt-every", "2", "--val-every", "4", "--threads", "1",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]
    run = ROOT / "runs" / name
    try:
        subprocess.run(base + ["--steps", "2"], cwd=ROOT, check=True, capture_output=True, timeout=600)
        subprocess.run(base + ["--steps", "4", "--resume", "--overwrite"], cwd=ROOT, check=True, capture_output=True,
                       timeout=600)
        import torch
        ck_path = tmp_path / "out" / "diffreg-depth-tiny-0.0.0.pt"
        ck = torch.load(ck_path, weights_only=False)
        assert ck["step"] == 4 and "optimizer" not in ck and ck["config"]["variant"] == "mono_depth"
        lines = [json.loads(x) for x in ck_path.with_suffix(".train-log.jsonl").read_text().splitlines()]
        assert any("val" in x and "abs_rel" in x["val"] for x in lines)
        subprocess.run([sys.executable, "export/export_depth.py", "--checkpoint", str(ck_path), "--out",
                        str(tmp_path / "art")], cwd=ROOT, check=True, capture_output=True, timeout=600)
        from service.pipeline.mono_depth import MonoDepthModel
        assert MonoDepthModel.load(tmp_path / "art", threads=1).manifest.version == "0.0.0"
    finally:
        import shutil
        shutil.rmtree(run, ignore_errors=True)
