"""What learning records besides the parameters: the training joints' support and the predicted pixel std."""

import numpy as np

from durablevs.core.support import model_support


def test_learn_records_the_training_joints_support(ur5_learned, ur5_data):
    sup = model_support(ur5_learned.model)
    q = ur5_data[0].joints
    assert sup.count == len(q)
    np.testing.assert_allclose(sup.mean, q.mean(0))
    np.testing.assert_array_equal(sup.hi, q.max(0))


def test_predicted_pixel_std_matches_the_error_against_the_truth(ur5_learned, ur5_data, ur5_cell):
    std = ur5_learned.model.meta["prediction_std_px"]
    assert len(std["cameras"]) == 2 and len(std["markers"]) == 3
    test = ur5_data[1]
    e = ur5_learned.model.predict_np(test.joints) - ur5_cell.true_model().predict_np(test.joints)
    actual = float(np.sqrt(np.nanmean(e**2)))  # per coordinate, as the std
    assert 0.5 * actual < std["overall"] < 2.0 * actual
