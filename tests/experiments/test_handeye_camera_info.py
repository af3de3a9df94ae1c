"""The hand-eye comparison's camera_info variant: the simulated checkerboard calibration is seeded and of the
stated size, becomes the dataset's prior centre, and the variant gets its own goals table with misses marked."""

import numpy as np

from durablevs.experiments.handeye_eval import (
    CI_CENTRE_PX,
    CI_FOCAL_REL,
    camera_info_data,
    camera_info_intrinsics,
    checks,
    section,
    summarize,
)
from durablevs.sim.zoo import make_zoo_cell


def test_camera_info_intrinsics_are_seeded_and_of_the_stated_size():
    rel, px = [], []
    for seed in range(40):
        cell = make_zoo_cell("ur5", 2, seed % 3)
        K = camera_info_intrinsics(cell, seed)
        assert np.array_equal(K, camera_info_intrinsics(cell, seed))
        f = K[:, :2] / cell.K_true[:, :2] - 1
        assert np.allclose(f[:, 0], f[:, 1])  # one focal error per camera (the aspect ratio is kept)
        # a tighter calibration is the same draw scaled
        assert np.allclose(camera_info_intrinsics(cell, seed, CI_FOCAL_REL / 3)[:, :2] / cell.K_true[:, :2] - 1, f / 3)
        rel += list(f[:, 0])
        px += list((K[:, 2:] - cell.K_true[:, 2:]).ravel())
    assert 0.6 * CI_FOCAL_REL < np.std(rel) < 1.4 * CI_FOCAL_REL
    assert 0.7 * CI_CENTRE_PX < np.std(px) < 1.3 * CI_CENTRE_PX
    cell = make_zoo_cell("iiwa7", 2, 1)
    ds = cell.dataset(10, 1, 0.4)
    d = camera_info_data(ds, cell, 1)
    assert np.array_equal(d.intrinsics, camera_info_intrinsics(cell, 1)) and not d.distortion.any()
    assert np.array_equal(d.pixels, ds.pixels, equal_nan=True) and not np.array_equal(ds.intrinsics, d.intrinsics)


def test_each_variant_gets_its_goals_and_misses_are_marked():
    def e(v):
        return {"cam_cam_distance_mm": v, "cam_cam_rotation_deg": v / 10, "axis_distance_mm": [v, v],
                "axis_angle_deg": [v / 10, 0.0], "marker_cam_mm": v / 2}

    rows = [{"family": "ur5", "seed": s, "ours": e(3.0), "ours_camera_info": e(1.0), "opencv_nominal": e(5.0),
             "opencv_true": e(2.0 if s < 3 else 5.0), "opencv_camera_info": e(0.5 if s < 5 else 5.0)}
            for s in range(20)]
    s = summarize(rows)
    c = {(x["variant"], x["quantity"]): x for x in checks(s)}
    assert not c[("ours", "cam_cam_distance_mm")]["passed"]  # 3 mm > 2 mm
    assert c[("ours_camera_info", "cam_cam_distance_mm")]["passed"]  # 1 mm, 20/20 and 20/20
    assert c[("ours", "marker_cam_mm")]["better_true"] == 17
    text = section({"config": {"cells": 20, "cameras": 2, "marker_size_m": 0.04, "samples": 50, "noise_px": 0.4,
                               "test_joints": 100}, "rows": rows, "summary": s, "checks": checks(s), "seconds": 60.0})
    assert "| ur5 | camera-camera distance (mm) | 3.00 | 1.00 | 5.00 | 5.00 | 5.00 |" in text
    # ours and ours + camera_info against OpenCV nominal / true / camera_info K
    assert "| ur5 | camera-camera distance (mm) | 20/20 | 17/20 | 15/20 | 20/20 | 20/20 | 15/20 |" in text
    # the camera_info column is reported, not a goal: 15/20 there does not fail the variant
    assert "| ur5 | cam_cam_distance_mm | **3.00** | 2 | 20/20 | **17/20** | 15/20 | **no** |" in text
    assert "| ur5 | cam_cam_distance_mm | 1.00 | 2 | 20/20 | 20/20 | 15/20 | yes |" in text
    assert "Goals for ours + camera_info prior (a checkerboard calibration): 3 of 3 met." in text
