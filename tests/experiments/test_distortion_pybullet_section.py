"""distortion_eval.pybullet_section: the PyBullet lens run says which lens it rendered and which the learner chose."""

from durablevs.experiments.distortion_eval import pybullet_section

ROW = {"env": "ur5", "train": 50, "test": 50, "learned_test_error_px": {"mean": 0.3},
       "true_geometry_error_px": {"mean": 0.31}, "ratio_mean": 0.97, "detection_rate": 1.0, "false_corners": 0}


def test_a_run_that_names_its_lens():
    row = {**ROW, "true_distortion": [[-0.3, 0, 0, 0, 0]] * 2, "image_size": [1280, 720],
           "true_focal_px": [1200.0, 1200.0], "lens_models": ["radial", "plumb_bob"],
           "lens_coefficients": [[-0.29, 0.01, 0, 0, 0, 0, 0, 0], [-0.31, 0.02, 0, 0, 0, 0, 0, 0]],
           "lens_shift_px": {"mean": 3.0, "max": 16.5, "max_normalised_radius": 0.34}}
    text = pybullet_section({"rows": [row], "learning_ok": True, "command": "sim_eval --focal 1200"})
    assert "k1 = -0.3 on every camera, 1280x720 images, f = 1200 px" in text
    assert "| ur5 | radial, plumb_bob | -0.290 / 0.010, -0.310 / 0.020 | 3.0 / 16.5 | 0.340 |" in text
    assert "(the image corner is at 0.611)" in text


def test_an_older_run_names_its_lens_from_the_command():
    cmd = "python -m durablevs.experiments.sim_eval --distortion=-0.3,0.1,0,0,0 --json"
    text = pybullet_section({"rows": [ROW], "learning_ok": True, "command": cmd})
    assert "k1 = -0.3, k2 = 0.1 on every camera (from the command), 640x480" in text
    assert "lens chosen" not in text
