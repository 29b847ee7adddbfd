"""Service settings from the environment (prefix ``DIFFREG_``), e.g. DIFFREG_MODEL_DIR, DIFFREG_ORT_THREADS."""
from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.pipeline import DEFAULT_HYPOTHESES, ESCALATE_HYPOTHESES

DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[1] / "artifacts" / "diffreg-pc2pc-0.2.0"
DEFAULT_NONRIGID_MODEL_DIR = Path(__file__).resolve().parents[1] / "artifacts" / "diffreg-nonrigid-0.1.1"
DEFAULT_I2C_MODEL_DIR = Path(__file__).resolve().parents[1] / "artifacts" / "diffreg-i2c-0.2.5"
DEFAULT_DEPTH_MODEL_DIR = Path(__file__).resolve().parents[1] / "artifacts" / "diffreg-depth-0.1.0"
# the values of DIFFREG_ONE_SHOT / DIFFREG_SECOND_LOOK, also the choices of the scripts' --one-shot / --second-look
ONE_SHOT_SETTINGS = ("none", "escalation", "pooled")
SECOND_LOOK_SETTINGS = ("none", "swap")


def _one_of(values: tuple[str, ...]) -> str:
    return "^(" + "|".join(values) + ")$"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DIFFREG_", extra="ignore", protected_namespaces=())

    model_dir: Path = Field(DEFAULT_MODEL_DIR, description="folder holding manifest.json and the ONNX graphs")
    nonrigid_model_dir: Path | None = Field(DEFAULT_NONRIGID_MODEL_DIR, description="model of mode=nonrigid; "
                                            "a folder without manifest.json (or 'none') disables that mode")
    i2c_model_dir: Path | None = Field(DEFAULT_I2C_MODEL_DIR, description="learned model of mode=image_to_cloud "
                                       "for RGB-only requests; a folder without manifest.json (or 'none') disables "
                                       "them (RGB-D requests use the rigid model and always work)")
    depth_model_dir: Path | None = Field(DEFAULT_DEPTH_MODEL_DIR, description="monocular depth model of "
                                         "mode=image_to_cloud for RGB-only requests (route depth, the default when "
                                         "present); a folder without manifest.json (or 'none') disables that route")
    max_image_pixels: int = Field(4096 * 4096, ge=256, description="largest accepted image or depth map, pixels "
                                  "(checked from the file header before decoding)")
    ort_threads: int = Field(2, ge=1, le=64, description="onnxruntime intra-op threads per process")
    max_upload_mb: float = Field(200.0, gt=0, description="largest accepted request body")
    max_points: int = Field(5_000_000, ge=10, description="largest accepted cloud, points")
    min_points: int = Field(100, ge=3, description="smallest accepted cloud, points")
    max_concurrency: int = Field(1, ge=1, description="registrations running at once (worker threads); with "
                                 "ort_threads each, keep max_concurrency x ort_threads <= cores")
    max_queue: int = Field(4, ge=0, description="admitted requests waiting for a worker; beyond that: 429")
    queue_timeout_s: float = Field(30.0, gt=0, description="longest wait for a worker before 503")
    request_timeout_s: float = Field(120.0, gt=0, description="default deadline of a /register request (504)")
    job_ttl_s: float = Field(600.0, gt=0, description="how long finished async jobs are kept")
    max_jobs: int = Field(64, ge=1, description="async jobs held at once (queued, running and finished)")
    max_num_steps: int = Field(100, ge=1)
    default_hypotheses: int = Field(DEFAULT_HYPOTHESES, ge=1, le=16, description="DDIM chains per request when the request "
                                    "does not say (num_hypotheses); see README 'Hypotheses and ambiguity'")
    escalate_hypotheses: int = Field(ESCALATE_HYPOTHESES, ge=0, le=16, description="DDIM chains in all when the "
                                     "answer of the first default_hypotheses is not 'ok' (requests without "
                                     "num_hypotheses only; 0 = never)")
    max_hypotheses: int = Field(8, ge=1, le=16)
    one_shot: str = Field("none", pattern=_one_of(ONE_SHOT_SETTINGS), description="rigid mode: the backbone's "
                          "one-shot plan (no denoiser) as one more hypothesis: none (default), escalation (with the "
                          "extra chains when an answer escalates), pooled (on every request); README 'Denoiser vs "
                          "one-shot matching'")
    second_look: str = Field("none", pattern=_one_of(SECOND_LOOK_SETTINGS), description="rigid mode: a second pass for answers "
                             "that are not 'ok' (swap: target to source at 768 superpoints, the more confident "
                             "answer kept); none (default). Its calibration must be refit with it: README 'Status'")
    log_level: str = "info"
    api_key: str | None = None
    cors_origins: list[str] = []


def get_settings() -> Settings:
    return Settings()


def served_switches() -> dict[str, str]:
    """The defaults of DIFFREG_ONE_SHOT / DIFFREG_SECOND_LOOK (as served), keyed one_shot / second_look: what the
    scripts' --one-shot / --second-look default to (bench.common.add_pipeline_switches, export/calibrate.py)."""
    return {k: Settings.model_fields[k].default for k in ("one_shot", "second_look")}
