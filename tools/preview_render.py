"""Write docs/render-preview.png: a few frames of a rendered CMU walk, depth above labels.

    /work/venv/bin/python tools/preview_render.py [--amc F --asf F] [--yaw DEG] [-o PNG]

Depth is drawn like a Kinect viewer (near bright, far dark, no measurement black), with the
Kinect-like sensor model on; labels use one colour per body part (legend on the right).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from edgemocap.frames import BODY_PARTS

ROOT = Path(__file__).resolve().parents[1]
CMU = Path(__file__).resolve().parents[2] / "shared" / "mocap" / "cmu" / "02"
PALETTE = np.array([
    (0, 0, 0), (230, 25, 75), (255, 225, 25), (245, 130, 48), (70, 240, 240),
    (60, 180, 75), (0, 130, 200), (145, 30, 180), (240, 50, 230), (250, 190, 212),
    (210, 245, 60), (0, 128, 128), (220, 190, 255), (170, 110, 40), (128, 128, 0),
    (255, 250, 200),
], dtype=np.uint8)


def depth_image(depth: np.ndarray, near: float = 0.5, far: float = 4.5) -> np.ndarray:
    grey = 255.0 - (np.clip(depth, near, far) - near) / (far - near) * 215.0
    return np.where(depth > 0, grey, 0).astype(np.uint8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--amc", default=str(CMU / "02_01.amc"))
    parser.add_argument("--asf", default=str(CMU / "02.asf"))
    parser.add_argument("--yaw", type=float, default=60.0)
    parser.add_argument("--frames", default="0,10,20,30", help="frame indices at 30 fps")
    parser.add_argument("-o", "--output", default=str(ROOT / "docs" / "render-preview.png"))
    args = parser.parse_args()

    from edgemocap.body.scene import render_motion

    wanted = [int(f) for f in args.frames.split(",")]
    tiles = []
    for index, (depth, labels, _, _) in enumerate(render_motion(
            args.amc, args.asf, distance=3.0, height=1.0, yaw_deg=args.yaw, pitch_deg=5.0,
            fps=30.0, noise="kinect", max_frames=max(wanted) + 1, seed=1)):
        if index in wanted:
            tiles.append((depth_image(depth), PALETTE[labels]))
    tiles = [(Image.fromarray(g).convert("RGB"), Image.fromarray(c)) for g, c in tiles]
    w, h = tiles[0][0].width // 2, tiles[0][0].height // 2  # half size: 4 frames fit a page
    legend_w = 130
    sheet = Image.new("RGB", (w * len(tiles) + legend_w, 2 * h), (255, 255, 255))
    for i, (grey, colour) in enumerate(tiles):
        sheet.paste(grey.resize((w, h), Image.LANCZOS), (i * w, 0))
        sheet.paste(colour.resize((w, h), Image.NEAREST), (i * w, h))
    draw = ImageDraw.Draw(sheet)
    x = w * len(tiles) + 8
    for k, part in enumerate(BODY_PARTS, start=1):
        y = h + 6 + 15 * (k - 1)
        draw.rectangle([x, y, x + 11, y + 11], fill=tuple(int(c) for c in PALETTE[k]))
        draw.text((x + 17, y), part, fill=(0, 0, 0))
    draw.text((x, 8), "depth: near bright,\nfar dark, none black\n\nlabels: 15 parts\n\n"
              "CMU 02_01 walk\n(mocap.cs.cmu.edu)", fill=(0, 0, 0))
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    print(f"wrote {out} ({sheet.width}x{sheet.height})")


if __name__ == "__main__":
    main()
