"""Pictures of the metrics, drawn with OpenCV: a contact sheet of renders against their photos and a plot of
predicted against reference cameras. Written as PNG beside ``eval``'s JSON."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from twoxplat.io.images import write_image
from twoxplat.io.preprocess import resize_area

#: Long side of each panel of the contact sheet (pixels); smaller images keep their size.
PANEL = 320
#: Absolute error (mean over RGB, images in [0, 1]) shown as the hottest colour of the heat map.
ERROR_RANGE = 0.25
_LABEL_H = 26
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE = (255, 255, 255)


def _panel_size(height: int, width: int) -> tuple[int, int]:
    scale = min(1.0, PANEL / max(height, width))
    return max(1, round(width * scale)), max(1, round(height * scale))


def error_heat_map(render: np.ndarray, photo: np.ndarray) -> np.ndarray:
    """``[H, W, 3]`` float RGB in [0, 1]: the mean absolute error of ``render`` and ``photo`` (``[H, W, 3]`` in
    [0, 1]) through the inferno colour map, black at 0 and yellow at :data:`ERROR_RANGE` and above."""
    err = np.abs(render.astype(np.float32) - photo.astype(np.float32)).mean(-1)
    level = np.clip(err / ERROR_RANGE * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return cv2.applyColorMap(level, cv2.COLORMAP_INFERNO)[..., ::-1].astype(np.float32) / 255.0


def sheet_row(name: str, render: np.ndarray, photo: np.ndarray, psnr: float | None,
              scored: np.ndarray | None = None) -> np.ndarray:
    """One row of the contact sheet, ``[h, w, 3]`` uint8 RGB: render | photo | error heat map (of the render
    against ``scored``, the photo as scored, e.g. with masked pixels set to the render's; default the photo), each
    at most :data:`PANEL` px on the long side, under a label with the name and PSNR."""
    w, h = _panel_size(*photo.shape[:2])
    heat = error_heat_map(render, photo if scored is None else scored)  # at the scored size, then shrunk
    panels = [resize_area(image, w, h) for image in (render, photo, heat)]
    gap = np.ones((h, 4, 3), np.float32)
    row = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
    row = (np.clip(row, 0, 1) * 255 + 0.5).astype(np.uint8)
    label = np.full((_LABEL_H, row.shape[1], 3), 255, np.uint8)
    text = f"{name}   PSNR {psnr:.2f} dB" if psnr is not None else f"{name}   PSNR inf (identical)"
    cv2.putText(label, text + "   (render | photo | error)", (4, 18), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([label, row], axis=0)


def write_contact_sheet(rows: list[np.ndarray], path: Path, overwrite: bool = False) -> Path:
    """Stack :func:`sheet_row` rows (padded to one width, white) into the PNG ``path`` (written atomically)."""
    width = max(r.shape[1] for r in rows)
    padded = [np.pad(r, ((0, 6), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return write_image(path, np.concatenate(padded, axis=0), overwrite=overwrite)


def _to_pixels(points: np.ndarray, box: tuple[int, int, int, int], centre: np.ndarray, span: float) -> np.ndarray:
    """Pixel positions ``[N, 2]`` int of plane points ``[N, 2]`` (the second axis up) inside ``box`` (x0, y0,
    width, height), ``centre`` in the middle and ``span`` over 90 % of the shorter side."""
    x0, y0, bw, bh = box
    scale = 0.9 * min(bw, bh) / span
    u = x0 + bw / 2 + (points[:, 0] - centre[0]) * scale
    v = y0 + bh / 2 - (points[:, 1] - centre[1]) * scale
    return np.stack([u, v], -1).round().astype(np.int32)


def write_pose_plot(pred_centers: np.ndarray, ref_centers: np.ndarray, pred_dirs: np.ndarray, ref_dirs: np.ndarray,
                    title: str, path: Path, overwrite: bool = False) -> Path:
    """Top (x-z) and side (z-y) views of the camera centres ``[N, 3]`` and viewing directions ``[N, 3]`` (unit,
    world frame of the reference) of the predicted (red rings, already Sim(3)-aligned) and the reference (green dots)
    cameras,
    each pair joined by a grey line, ``title`` above; a PNG at ``path`` (written atomically)."""
    size, head = 480, 56
    canvas = np.full((head + size, 2 * size, 3), 255, np.uint8)
    cv2.putText(canvas, title, (10, 22), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "reference (dot)", (10, 46), _FONT, 0.5, (40, 160, 40), 1, cv2.LINE_AA)
    cv2.putText(canvas, "predicted (ring)", (160, 46), _FONT, 0.5, (210, 40, 40), 1, cv2.LINE_AA)
    everything = np.concatenate([pred_centers, ref_centers])
    extent = float(np.ptp(everything, axis=0).max()) or 1.0
    arrow = 0.08 * extent
    # OpenCV axes: x right, y down, z forward. Top view: x right, z up; side view: z right, -y up.
    for k, (axes, sign, name) in enumerate((((0, 2), (1, 1), "top: x right, z up"),
                                            ((2, 1), (1, -1), "side: z right, -y up"))):
        box = (k * size, head, size, size)

        def plane(p: np.ndarray, axes=axes, sign=sign) -> np.ndarray:
            return p[:, list(axes)] * np.array(sign, np.float64)

        flat = plane(everything)
        centre = (flat.min(0) + flat.max(0)) / 2

        def at(p: np.ndarray, box=box, centre=centre, plane=plane) -> list[tuple[int, int]]:
            return [tuple(map(int, q)) for q in _to_pixels(plane(p), box, centre, extent)]

        cv2.rectangle(canvas, (box[0] + 2, box[1] + 2), (box[0] + size - 3, box[1] + size - 3), (200, 200, 200), 1)
        cv2.putText(canvas, name, (box[0] + 8, box[1] + 20), _FONT, 0.45, (90, 90, 90), 1, cv2.LINE_AA)
        p, r = at(pred_centers), at(ref_centers)
        for a, b in zip(p, r):
            cv2.line(canvas, a, b, (170, 170, 170), 1, cv2.LINE_AA)
        for start, end, colour, ring in ((r, at(ref_centers + arrow * ref_dirs), (40, 160, 40), False),
                                         (p, at(pred_centers + arrow * pred_dirs), (210, 40, 40), True)):
            for a, b in zip(start, end):
                cv2.arrowedLine(canvas, a, b, colour, 1, cv2.LINE_AA, tipLength=0.3)
                cv2.circle(canvas, a, 6 if ring else 3, colour, 1 if ring else -1, cv2.LINE_AA)
    return write_image(path, canvas, overwrite=overwrite)
