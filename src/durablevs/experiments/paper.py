"""The paper's numbers, quoted (DURableVS paper, Tables I and II; measured on a 2.40 GHz Intel i9 laptop)."""


PAPER_TABLE1 = {  # environment -> samples -> method -> mean test pixel error
    "UR5 (sim)": {
        50: {"nn1": 26.45, "nn2": 13.87, "nn3": 70.51, "nn4": 12.43, "nofull": 10.91, "onlyfull": 8.92, "dvs": 0.64},
        75: {"nn1": 15.00, "nn2": 14.35, "nn3": 85.45, "nn4": 9.15, "nofull": 11.40, "onlyfull": 4.36, "dvs": 0.64},
        100: {"nn1": 20.45, "nn2": 11.35, "nn3": 79.34, "nn4": 10.36, "nofull": 12.54, "onlyfull": 3.04, "dvs": 0.63},
    },
    "Xarm (sim)": {
        50: {"nn1": 39.27, "nn2": 27.15, "nn3": 27.82, "nn4": 23.00, "nofull": 7.54, "onlyfull": 31.02, "dvs": 0.37},
        75: {"nn1": 38.24, "nn2": 19.47, "nn3": 29.05, "nn4": 16.08, "nofull": 7.58, "onlyfull": 0.36, "dvs": 0.36},
        100: {"nn1": 33.80, "nn2": 14.76, "nn3": 16.90, "nn4": 14.01, "nofull": 9.40, "onlyfull": 0.36, "dvs": 0.36},
    },
    "UR5 (real)": {
        50: {"nn1": 60.28, "nn2": 3.56, "nn3": 29.61, "nn4": 4.48, "nofull": 6.46, "onlyfull": 4.64, "dvs": 0.36},
        75: {"nn1": 60.27, "nn2": 23.00, "nn3": 28.99, "nn4": 3.96, "nofull": 9.28, "onlyfull": 4.25, "dvs": 0.37},
        100: {"nn1": 60.27, "nn2": 3.62, "nn3": 59.69, "nn4": 5.58, "nofull": 6.53, "onlyfull": 4.84, "dvs": 0.36},
    },
    "Baxter (real)": {
        50: {"nn1": 16.07, "nn2": 13.54, "nn3": 16.25, "nn4": 14.76, "nofull": 7.87, "onlyfull": 12.17, "dvs": 2.40},
        75: {"nn1": 12.61, "nn2": 11.02, "nn3": 14.48, "nn4": 8.88, "nofull": 12.36, "onlyfull": 2.21, "dvs": 2.20},
        100: {"nn1": 13.83, "nn2": 9.57, "nn3": 11.31, "nn4": 7.93, "nofull": 7.58, "onlyfull": 2.01, "dvs": 2.00},
    },
}

# Table II rows: key -> (label, the paper's time in seconds)
TABLE2 = {
    "forward_kinematics": ("Forward Kinematics", 0.0012),
    "forward_camera_feature": ("Forward Camera/Feature", 0.0014),
    "forward_full_model": ("Forward Full Model", 0.0025),
    "gradient_full_model": ("Gradient Full Model", 0.0161),
    "gradient_kinematics": ("Gradient Kinematics", 0.0126),
    "gradient_camera_feature": ("Gradient Camera/Feature", 0.0091),
    "infer_pose_from_image": ("Infer Pose from Image", 0.0005),
    "infer_joints_from_pose": ("Infer Joints from Pose", 0.1012),
    "infer_joints_from_image": ("Infer Joints from Image", 0.1025),
    "learn_50_samples": ("Learn from 50 samples", None),  # the paper says only "in less than a minute"
}
PAPER_LEARN_TEXT = "< 60 s (text: 'in less than a minute')"
