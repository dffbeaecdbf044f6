"""Example crops of the hard study's scenes: the project's simulator and the independent
generator, at the demo's dose and at a quarter of it, with the true endpoints marked.

Run: ``python benchmarks/scene_examples.py --out docs/studies/hard-scenes.png``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pm3opt.geometry import Geometry
from pm3opt.simulate.images import Anatomy, ImageSettings, random_marker_pair, render_projection
from pm3opt.simulate.independent import IndependentScene, render_independent


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pm3opt.figures import save_figure

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("hard-scenes.png"))
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args()
    geometry = Geometry()
    rng = np.random.default_rng(args.seed)
    ref = random_marker_pair(rng)
    angles = (30.0, 120.0, 210.0)
    fig, axes = plt.subplots(4, len(angles), figsize=(9, 12), constrained_layout=True)
    rows = [
        ("project, demo dose", lambda phi: render_projection(geometry, ref, phi, anatomy=Anatomy.near_markers(3),
                                                              settings=ImageSettings(bend_mm=0.3), rng=rng)),
        ("project, 1/4 dose", lambda phi: render_projection(geometry, ref, phi, anatomy=Anatomy.near_markers(3),
                                                             settings=ImageSettings(i0_quanta=10000.0, bend_mm=0.3),
                                                             rng=rng)),
        ("independent, demo dose", lambda phi: render_independent(geometry, ref, phi, IndependentScene(3, 700.0, 0.3))),
        ("independent, 1/4 dose", lambda phi: render_independent(geometry, ref, phi, IndependentScene(3, 175.0, 0.3))),
    ]  # fmt: skip
    for r, (label, render) in enumerate(rows):
        for c, phi in enumerate(angles):
            image = render(phi).astype(float)
            truth = geometry.project(ref, phi)
            centre = np.rint(truth.mean(axis=0)).astype(int)
            half = 40
            crop = -np.log(
                np.maximum(image[centre[1] - half : centre[1] + half, centre[0] - half : centre[0] + half], 1)
            )
            ax = axes[r, c]
            ax.imshow(crop, cmap="gray", interpolation="nearest")
            rel = truth - (centre - half)
            ax.plot(rel[:, 0], rel[:, 1], "r+", ms=6, mew=0.8)
            ax.set_title(f"{label}, kV {phi:.0f} deg", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    save_figure(fig, args.out)
    plt.close(fig)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
