#!/usr/bin/env python3
"""The position std one view leaves on a Gaussian, per ``info_noise_scale`` k.

For ``active_perception.Settings.info_noise_scale`` (docs/simulator.md, "The
information-noise regime"): a fronto-parallel 1 m x 1 m patch of Gaussians on the mapper's
5 cm grid at depth d, seen once by the experiment's 160x120 camera (fx 131.25 px); the
information model's H_i of the 20 Gaussians nearest the optical axis (SensorNoise with every
sigma times k) on top of the prior (reg = 1 / prior_std^2), and the mean of their largest
std sqrt(lambda_max((H_i + reg I)^-1)), with the per-pixel depth sigma for comparison.

    .venv/bin/python scripts/ap_one_view_std.py
"""
import numpy as np
import torch

from semsafe_ros.experiments import active_perception as ap
from semsafe_ros.render.camera import PinholeCamera
from semsafe_ros.render.information import SensorNoise, position_information
from semsafe_ros.render.synthetic import plane_map

SCALES = (1, 10, 30, 100)


def main():
    torch.set_num_threads(1)
    s = ap.Settings()
    c = ap.camera_intrinsics(s)
    cam = PinholeCamera(c.fx, c.fy, c.cx, c.cy, c.width, c.height)
    print('depth [m] | pixel sigma_z [cm] | ' + ' | '.join(f'k={k}: std [cm]' for k in SCALES))
    for d in (1.0, 2.0, 3.0, 4.0):
        g = plane_map((0.0, 0.0, d), (1, 0, 0), (0, 1, 0), 1.0, 1.0, 0.05, thickness=0.005,
                      rng=np.random.default_rng(0))
        H1 = np.asarray(position_information(g, cam, np.eye(4), SensorNoise()), float)
        mid = np.argsort(np.linalg.norm(g.means[:, :2], axis=1))[:20]
        cells = []
        for k in SCALES:
            cov = np.linalg.inv(H1[mid] / k ** 2 + s.reg * np.eye(3))
            cells.append(f'{100 * np.sqrt(np.linalg.eigvalsh(cov)[:, -1]).mean():.1f}')
        print(f'{d:g} | {100 * SensorNoise().depth_sigma(d):.1f} | ' + ' | '.join(cells))


if __name__ == '__main__':
    main()
