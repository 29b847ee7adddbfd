"""MonoDepthModel: metric depth from one RGB image (variant "mono_depth", ``export/export_depth.py``).

    image (H, W, 3) uint8 -> resized to about the model's training pixel count (aspect kept, multiples of 8;
    K scaled with it) -> depth.onnx (image in [0, 1], rays from K) -> depth (h, w) metres, K at (w, h)

The RGB-only image-to-cloud route lifts the image with it (``service.pipeline.image_to_cloud``).
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.errors import ModelContractError
from service.pipeline.images import Intrinsics
from service.pipeline.manifest import ModelManifest

INPUTS = ("image", "rays")
MULTIPLE = 8


def ray_grid(width: int, height: int, k: Intrinsics) -> NDArray[np.float32]:
    """(1, 2, H, W) ((u - cx) / fx, (v - cy) / fy) at integer pixel centres (``models.depth.ray_grid``)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy])[None].astype(np.float32)


class MonoDepthModel:
    def __init__(self, manifest: ModelManifest, threads: int) -> None:
        self.manifest = manifest.require_variant("mono_depth")
        self.config = manifest.config
        self.graph = manifest.open_graph("depth", threads)
        got = [v.name for v in self.graph.session.get_inputs()]
        if sorted(got) != sorted(INPUTS) or "depth" not in self.graph.output_names:
            raise ModelContractError(f"depth graph: inputs {got}, outputs {self.graph.output_names}; the RGB-only "
                                     f"route feeds {list(INPUTS)} and reads 'depth'")
        self.train_size = (int(self.config.get("width", 160)), int(self.config.get("height", 120)))
        self.min_depth = float(self.config.get("min_depth", 0.3))
        self.max_depth = float(self.config.get("max_depth", 10.0))

    @classmethod
    def load(cls, model_dir: Path | str, threads: int = 2) -> "MonoDepthModel":
        return cls(ModelManifest.load(Path(model_dir)), threads)

    def input_size(self, width: int, height: int) -> tuple[int, int]:
        """About the training pixel count, aspect kept, multiples of 8 (at least 2 x 8 per side)."""
        tw, th = self.train_size
        s = math.sqrt(tw * th / float(width * height))
        m = MULTIPLE
        return (max(2 * m, int(round(width * s / m)) * m), max(2 * m, int(round(height * s / m)) * m))

    def predict(self, image: NDArray[np.uint8], k: Intrinsics) -> tuple[NDArray[np.float32], Intrinsics, float]:
        """image (H, W, 3) uint8 with its intrinsics -> (depth (h, w) metres, clipped to the training range;
        the intrinsics at (w, h); milliseconds)."""
        from PIL import Image

        h, w = image.shape[:2]
        iw, ih = self.input_size(w, h)
        small = image if (iw, ih) == (w, h) else \
            np.asarray(Image.fromarray(image).resize((iw, ih), Image.Resampling.BILINEAR), dtype=np.uint8)
        # per-axis resize factors; Intrinsics.scaled takes one, so scale x and y separately
        sx, sy = iw / w, ih / h
        ks = Intrinsics(k.fx * sx, k.fy * sy, (k.cx + 0.5) * sx - 0.5, (k.cy + 0.5) * sy - 0.5)
        t0 = time.perf_counter()
        out = self.graph.run(image=(small.astype(np.float32) / 255.0).transpose(2, 0, 1)[None],
                             rays=ray_grid(iw, ih, ks))["depth"]
        ms = (time.perf_counter() - t0) * 1000.0
        return np.clip(out[0, 0], self.min_depth, self.max_depth).astype(np.float32), ks, ms

    def info(self) -> dict[str, Any]:
        return self.manifest.info()
