"""Held-out localisation error of stage 0's vision tower (``collabvla train --stage 0`` writes it).

For each object of a held-out frame (boxes from simulator state), the nearest detection of the
``LocalisationHead``: its centre error in pixels, whether it lies within one patch (recall), and whether it names
the right colour. For scale, the error of always answering the objects' mean position is reported beside it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from collabvla.data.scene_labels import COLOUR_CLASSES


@torch.no_grad()
def localisation_error(model, dataset, max_samples: int = 256, batch_size: int = 16) -> dict[str, Any]:
    """Localisation metrics of ``model`` (a ``CollabVLA``) on a stage-0 ``dataset``'s first ``max_samples``."""
    size = model.config.image_size
    patch = size / int(round(model.num_patches**0.5))
    was_training = model.training
    model.eval()
    errors, hits, colours, truth = [], [], [], []
    n = min(len(dataset), max_samples)
    for start in range(0, n, batch_size):
        samples = [dataset[i] for i in range(start, min(n, start + batch_size))]
        _, patches = model.encode_images(model.processor.pixels([s.image for s in samples]), with_patches=True)
        found = model.localisation_head.locate(patches)
        for sample, dets in zip(samples, found, strict=True):
            for cx, cy, _, _, cls in np.asarray(sample.objects).reshape(-1, 5):
                truth.append((cx * size, cy * size))
                if not dets:
                    errors.append(float("nan"))
                    hits.append(False)
                    colours.append(False)
                    continue
                dist = [np.hypot((dx - cx) * size, (dy - cy) * size) for dx, dy, _ in dets]
                j = int(np.argmin(dist))
                errors.append(float(dist[j]))
                hits.append(dist[j] <= patch)
                colours.append(dets[j][2] == int(cls))
    if was_training:
        model.train()
    if not truth:
        raise ValueError("localisation_error: the held-out samples show no object")
    pts = np.asarray(truth)
    baseline = float(np.mean(np.hypot(*(pts - pts.mean(0)).T)))
    err = np.asarray(errors)
    matched = err[np.isfinite(err)]
    return {
        "samples": n,
        "objects": len(truth),
        "centre_error_px": float(matched.mean()) if matched.size else float("nan"),
        "centre_error_median_px": float(np.median(matched)) if matched.size else float("nan"),
        "recall": float(np.mean(hits)),
        "colour_accuracy": float(np.mean(colours)),
        "mean_position_baseline_px": baseline,
        "patch_px": patch,
        "image_size": size,
        "colour_classes": list(COLOUR_CLASSES),
    }
