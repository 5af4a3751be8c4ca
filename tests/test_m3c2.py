"""M3C2 change distances on the real Autzen BMX epochs, against a direct per-core computation."""

import warnings

import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.compare import SIGNIFICANT_UNDEFINED, M3C2Params, default_core_points, m3c2, signed_distances
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.prep import local_shape
from gaussianfusion_core.register import estimate_spacing
from tests.conftest import BMX_2010, BMX_2023

PARAMS = M3C2Params(normal_radius=3.0, cylinder_radius=2.0, cylinder_halflength=10.0)


@pytest.fixture(scope="module")
def epochs():
    return read_cloud(BMX_2010), read_cloud(BMX_2023)


def _direct(reference: PointCloud, compared: PointCloud, core: np.ndarray, p: M3C2Params) -> dict:
    """The published definition at one core point, written plainly."""
    ref, cmp_ = reference.absolute_xyz, compared.absolute_xyz
    near = ref[np.linalg.norm(ref - core, axis=1) <= p.normal_radius]
    normal = np.linalg.eigh(np.cov((near - near.mean(axis=0)).T, bias=True))[1][:, 0]
    normal = normal if normal[2] >= 0 else -normal
    out = {}
    for suffix, points in (("1", ref), ("2", cmp_)):
        offsets = points - core
        along = offsets @ normal
        radial = np.linalg.norm(offsets - np.outer(along, normal), axis=1)
        inside = along[(radial <= p.cylinder_radius) & (np.abs(along) <= p.cylinder_halflength)]
        out[f"mean{suffix}"], out[f"std{suffix}"], out[f"count{suffix}"] = inside.mean(), inside.std(), len(inside)
    out["distance"] = out["mean2"] - out["mean1"]
    out["uncertainty"] = 1.96 * np.sqrt(out["std1"] ** 2 / out["count1"] + out["std2"] ** 2 / out["count2"])
    return out


def test_m3c2_matches_the_direct_definition_at_core_points(epochs):
    reference, compared = epochs
    core = reference.select(np.arange(0, len(reference), 40))
    result = m3c2(reference, compared, core, PARAMS)
    for i, point in enumerate(core.absolute_xyz):
        expected = _direct(reference, compared, point, PARAMS)
        if expected["count1"] < 2 or expected["count2"] < 2:
            continue
        assert result.attrs["distance"][i] == pytest.approx(expected["distance"], abs=1e-9)
        assert result.attrs["uncertainty"][i] == pytest.approx(expected["uncertainty"], abs=1e-9)
        assert result.attrs["count1"][i] == expected["count1"] and result.attrs["count2"][i] == expected["count2"]
        assert result.attrs["std_dev2"][i] == pytest.approx(expected["std2"], abs=1e-9)
        assert result.attrs["significant"][i] == (abs(expected["distance"]) > expected["uncertainty"])


def test_cores_with_an_empty_cylinder_on_a_side_are_undefined_not_insignificant(epochs):
    """The compared epoch cut to its western half: cores in the east have nothing to compare with.
    They must read as undefined (NaN distance, significant = 255), never as measured and not
    significant (0); which cores those are is counted plainly per core."""
    reference, compared = epochs
    west = compared.select(np.flatnonzero(compared.xyz[:, 0] < np.median(compared.xyz[:, 0])))
    core = reference.select(np.arange(0, len(reference), 40))
    result = m3c2(reference, west, core, PARAMS)
    with warnings.catch_warnings():                    # the plain definition's means of empty cylinders
        warnings.simplefilter("ignore", RuntimeWarning)
        counts = np.array([[_direct(reference, west, point, PARAMS)[f"count{side}"] for side in "12"]
                           for point in core.absolute_xyz])
    undefined = (counts < 2).any(axis=1)
    assert 0.2 < undefined.mean() < 0.8
    assert np.array_equal(result.attrs["significant"] == SIGNIFICANT_UNDEFINED, undefined)
    assert np.isnan(result.attrs["distance"][undefined]).all() and np.isnan(result.attrs["uncertainty"][undefined]).all()
    assert np.isfinite(result.attrs["distance"][~undefined]).all()
    assert set(np.unique(result.attrs["significant"][~undefined])) <= {0, 1}


def test_a_cloud_against_itself_has_zero_distance_and_nothing_significant(epochs):
    reference, _ = epochs
    result = m3c2(reference, reference, reference, PARAMS)
    defined = ~np.isnan(result.attrs["distance"])
    assert defined.mean() > 0.9
    np.testing.assert_allclose(result.attrs["distance"][defined], 0, atol=1e-9)
    assert not (result.attrs["significant"] == 1).any()


def test_a_known_vertical_shift_is_measured_along_the_normals(epochs):
    reference, _ = epochs
    lifted = PointCloud(reference.xyz + [0, 0, 0.5], reference.origin, reference.crs)
    result = m3c2(reference, lifted, reference, PARAMS)
    normal_z = result.attrs["normal_z"]
    expected = 0.5 * normal_z  # a vertical lift seen along each surface normal
    defined = ~np.isnan(result.attrs["distance"])
    error = np.abs(result.attrs["distance"][defined] - expected[defined])
    assert defined.mean() > 0.9 and np.median(error) < 0.02  # cylinders see slightly different points


def test_the_2023_survey_shows_significant_change_against_2010(epochs):
    reference, compared = epochs
    params = M3C2Params().resolved(estimate_spacing(reference))
    result = m3c2(reference, compared, default_core_points(reference, params), params)
    assert (result.attrs["significant"] == 1).sum() > len(result) / 2
    assert set(result.attrs) >= {"distance", "uncertainty", "significant", "std_dev1", "std_dev2",
                                 "count1", "count2"}


def test_signed_distances_follow_the_reference_normals(epochs):
    reference, _ = epochs
    normals = local_shape(reference, 10).normals
    lifted = PointCloud(reference.xyz + [0, 0, 0.3], reference.origin, reference.crs)
    distances = signed_distances(lifted, reference, normals)
    np.testing.assert_allclose(distances, 0.3 * normals[:, 2], atol=1e-9)


def test_random_halves_of_a_real_tile_are_flagged_as_often_as_the_level_of_detection_flags_gaussian_samples():
    """Two seeded random halves of the IGN fixture tile (60,653 real points; the halves derived)
    hold no true change: the share of defined cores M3C2 flags significant (13.2 %, far above the
    nominal 5 %) is the share the level of detection itself gives two independent Gaussian samples
    of the same counts (13.5 %, ``benchmarks/m3c2_halves.predicted_false_rates``), within 1.5
    points overall and in each bin of the smaller count that holds 1,000 cores or more: the
    excess comes from the normal quantile applied to a few points a side, not from the geometry."""
    from benchmarks.m3c2_halves import BINS, halves_m3c2, predicted_false_rates
    from tests.conftest import FIXTURES

    significant, count1, count2, _ = halves_m3c2(FIXTURES / "flights" / "ign-77055-627760" /
                                                 "test_data_77055_627760_LA93_IGN69.laz")
    predicted = predicted_false_rates(count1, count2)
    assert abs(significant.mean() - predicted.mean()) < 0.015 and significant.mean() > 0.10
    smaller = np.minimum(count1, count2)
    for low, high in BINS:
        chosen = (smaller >= low) & (smaller < (high or np.iinfo(np.int64).max))
        if chosen.sum() >= 1000:
            assert abs(significant[chosen].mean() - predicted[chosen].mean()) < 0.015, (low, high)
