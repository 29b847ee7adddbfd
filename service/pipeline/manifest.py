"""ModelManifest: load ``manifest.json``, verify graph hashes, metadata and I/O, or raise ModelContractError."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.errors import ModelContractError
from service.pipeline.graphs import OrtGraph

SUPPORTED_FORMAT_VERSIONS = (1,)
REQUIRED_GRAPHS = ("backbone", "denoiser")
VARIANT_GRAPHS = {"mono_depth": ("depth",)}   # one-pass models: their graphs, and no DDIM schedule


@dataclass(frozen=True)
class ModelManifest:
    path: Path
    data: dict[str, Any]

    @property
    def config(self) -> dict[str, Any]:
        return self.data["config"]

    @property
    def model_name(self) -> str:
        return str(self.data["model_name"])

    @property
    def version(self) -> str:
        return str(self.data["version"])

    def require_variant(self, variant: str) -> "ModelManifest":
        """This manifest, or ModelContractError when it is another variant's (a mode given the wrong folder)."""
        if self.data.get("variant") != variant:
            raise ModelContractError(f"{self.path}: variant {self.data.get('variant')!r}, expected {variant!r}")
        return self

    def info(self) -> dict[str, Any]:
        """What /models shows about this model."""
        d = self.data
        return {"model_name": d["model_name"], "version": d["version"], "variant": d.get("variant"),
                "git_commit": d.get("git_commit"), "exported_at": d.get("exported_at"),
                "graphs": {k: {"file": v["file"], "sha256": v["sha256"]} for k, v in d["graphs"].items()},
                "config": d["config"],
                "default_num_steps": len(d["schedule"]["timesteps"]) - 1 if "schedule" in d else None}

    @classmethod
    def load(cls, model_dir: Path) -> "ModelManifest":
        path = Path(model_dir) / "manifest.json"
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError as e:
            raise ModelContractError(f"no manifest.json in {model_dir}") from e
        except (OSError, ValueError) as e:
            raise ModelContractError(f"unreadable manifest {path}: {e}") from e
        if not isinstance(data, dict):
            raise ModelContractError(f"manifest {path} is not a JSON object")
        one_pass = VARIANT_GRAPHS.get(data.get("variant"))  # type: ignore[arg-type]
        for key in ("format_version", "model_name", "version", "config", "graphs") + (() if one_pass else ("schedule",)):
            if key not in data:
                raise ModelContractError(f"manifest {path} lacks required key {key!r}")
        if data["format_version"] not in SUPPORTED_FORMAT_VERSIONS:
            raise ModelContractError(f"manifest format_version {data['format_version']} not in {SUPPORTED_FORMAT_VERSIONS}")
        for g in one_pass or REQUIRED_GRAPHS:
            if g not in data["graphs"]:
                raise ModelContractError(f"manifest {path} declares no {g!r} graph")
        if one_pass:
            return cls(path, data)
        sch = data["schedule"]
        ab, ts = sch.get("alpha_bar", []), sch.get("timesteps", [])
        if len(ab) != sch.get("num_train_timesteps") or not ts or ts[-1] != 0 or any(a <= b for a, b in zip(ts, ts[1:])):
            raise ModelContractError("manifest schedule is inconsistent (alpha_bar length or timesteps order)")
        return cls(path, data)

    def open_graph(self, name: str, threads: int) -> OrtGraph:
        """Hash-check, open and contract-check one graph."""
        spec = self.data["graphs"][name]
        gpath = self.path.parent / spec["file"]
        try:
            digest = hashlib.sha256(gpath.read_bytes()).hexdigest()
        except OSError as e:
            raise ModelContractError(f"{name}: cannot read {gpath}: {e}") from e
        if digest != spec["sha256"]:
            raise ModelContractError(f"{name}: sha256 of {gpath.name} is {digest}, manifest says {spec['sha256']}")
        graph = OrtGraph(str(gpath), spec, threads, name)
        want = json.dumps(self.config, sort_keys=True)
        got = graph.metadata.get("diffreg.config")
        if got is None:
            raise ModelContractError(f"{name}: graph has no diffreg.config metadata")
        if json.loads(got) != json.loads(want):
            raise ModelContractError(f"{name}: graph diffreg.config differs from manifest config")
        return graph
