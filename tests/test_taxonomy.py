import numpy as np

from v4c_env import taxonomy


def test_categories_follow_the_official_order():
    av2 = __import__("pytest").importorskip("av2.evaluation")
    assert taxonomy.CATEGORIES == tuple(c.value for c in av2.SensorCompetitionCategories)


def test_mean_speeds_are_the_official_ones():
    constants = __import__("pytest").importorskip("av2.evaluation.forecasting.constants")
    assert taxonomy.MEAN_SPEED_M_PER_S == dict(constants.CATEGORY_TO_VELOCITY_M_PER_S)
    assert np.allclose(
        taxonomy.MEAN_SPEED_BY_ID, [constants.CATEGORY_TO_VELOCITY_M_PER_S[c] for c in taxonomy.CATEGORIES]
    )


def test_every_class_has_a_group_and_static_classes_are_static():
    assert set(taxonomy.CLASS_GROUP) == set(taxonomy.CATEGORIES)
    assert all(taxonomy.CLASS_GROUP[c] == "static" for c in taxonomy.ALWAYS_STATIC)
    assert taxonomy.ALWAYS_STATIC_MASK.sum() == 6


def test_unknown_class_name_is_named():
    import pytest

    with pytest.raises(ValueError, match="UFO"):
        taxonomy.class_id("UFO")
