"""Raster reading and bilinear sampling of orthophoto bands onto real LiDAR points."""

import numpy as np
import pytest
import rasterio
from rasterio.warp import Resampling, calculate_default_transform, reproject
from scipy import ndimage

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud, read_raster
from gaussianfusion_core.io.raster import Raster
from gaussianfusion_core.transfer import sample_raster
from tests.conftest import AUTZEN_JPG, AUTZEN_LAS, IGN_IRC, IGN_LAZ, IGN_RGB

RGB = ["red", "green", "blue"]


@pytest.fixture(scope="module")
def tile():
    return read_cloud(IGN_LAZ)


def test_geotiff_and_world_file_rasters_are_georeferenced():
    ortho = read_raster(IGN_RGB)
    assert ortho.data.shape == (3, 252, 252) and ortho.crs is not None
    np.testing.assert_allclose(ortho.bounds(), (770549.8, 6277549.8, 770600.2, 6277600.2), atol=1e-6)
    autzen = read_raster(AUTZEN_JPG)  # georeferenced by autzen.wld alone
    world = [float(v) for v in (AUTZEN_JPG.with_suffix(".wld")).read_text().split()]
    assert autzen.crs is None
    assert autzen.transform[0] == world[0] and autzen.transform[4] == world[3]
    assert autzen.transform[2] == pytest.approx(world[4] - world[0] / 2)  # centre → corner


def test_bilinear_sampling_matches_direct_interpolation_of_every_band(tile):
    ortho = read_raster(IGN_RGB)
    sample = sample_raster(tile, ortho, RGB)
    with rasterio.open(IGN_RGB) as dataset:
        cols, rows = ~dataset.transform @ (tile.absolute_xyz[:, 0], tile.absolute_xyz[:, 1])
        pixels = dataset.read().astype(np.float64)
    valid = ~np.all(pixels == 255, axis=0)
    for band, name in enumerate(RGB):
        expected = ndimage.map_coordinates(pixels[band], [rows - 0.5, cols - 0.5], order=1, mode="nearest") / 255
        fully_valid = ndimage.map_coordinates(valid.astype(float), [rows - 0.5, cols - 0.5], order=1,
                                              mode="nearest") > 1 - 1e-9
        np.testing.assert_allclose(sample.values[name][fully_valid], expected[fully_valid], atol=1e-5)
    assert (sample.confidence > 0).all()  # the orthophoto covers the tile exactly


def test_points_outside_the_raster_get_confidence_zero_and_no_colour():
    autzen = read_cloud(AUTZEN_LAS)
    ortho = read_raster(AUTZEN_JPG)
    sample = sample_raster(autzen, ortho, RGB)
    xmin, ymin, xmax, ymax = ortho.bounds()
    x, y = autzen.absolute_xyz[:, 0], autzen.absolute_xyz[:, 1]
    outside = (x < xmin) | (x > xmax) | (y < ymin) | (y > ymax)
    assert outside.sum() > 1000  # the cloud runs past the orthophoto's southern edge
    np.testing.assert_array_equal(sample.confidence == 0, outside)
    assert np.isnan(sample.values["red"][outside]).all()
    assert len(sample.values["red"]) == len(autzen)  # flagged, never dropped


def test_nodata_pixels_give_zero_confidence_not_black(tile):
    ortho = read_raster(IGN_RGB)
    data = ortho.data.copy()
    data[:, :126, :] = 255  # the northern half becomes no-data (all bands at the no-data value)
    masked = Raster(data, ortho.transform, ortho.crs, 255, ortho.path)
    sample = sample_raster(tile, masked, RGB)
    unmasked = sample_raster(tile, ortho, RGB)
    north = tile.absolute_xyz[:, 1] > ortho.bounds()[3] - 126 * 0.2 + 0.2
    south = tile.absolute_xyz[:, 1] < ortho.bounds()[3] - 126 * 0.2 - 0.2
    assert (sample.confidence[north] == 0).all() and np.isnan(sample.values["red"][north]).all()
    np.testing.assert_array_equal(sample.confidence[south], unmasked.confidence[south])
    assert (sample.confidence[south] > 0).all()


def test_near_infrared_band_lands_on_points_as_nir(tile):
    sample = sample_raster(tile, read_raster(IGN_IRC), ["nir", "", ""])
    assert set(sample.values) == {"nir"}
    assert 0.05 < np.nanmean(sample.values["nir"]) < 0.95


def test_raster_in_another_crs_is_sampled_by_reprojecting_the_points(tile, tmp_path):
    warped_path = tmp_path / "rgb_web_mercator.tif"
    with rasterio.open(IGN_RGB) as source:
        transform, width, height = calculate_default_transform(
            source.crs, "EPSG:3857", source.width, source.height, *source.bounds)
        profile = source.profile | {"crs": "EPSG:3857", "transform": transform, "width": width, "height": height}
        with rasterio.open(warped_path, "w", **profile) as target:
            for band in range(1, 4):
                reproject(rasterio.band(source, band), rasterio.band(target, band),
                          resampling=Resampling.bilinear, dst_nodata=255)
    direct = sample_raster(tile, read_raster(IGN_RGB), RGB)
    via_mercator = sample_raster(tile, read_raster(warped_path), RGB)
    both = (direct.confidence == 1) & (via_mercator.confidence == 1)
    assert both.mean() > 0.9
    error = np.abs(direct.values["red"][both] - via_mercator.values["red"][both])
    assert np.median(error) < 0.03  # same colours after a resampling round


def test_raster_that_does_not_overlap_the_cloud_is_refused(tile):
    ortho = read_raster(IGN_RGB)
    a, b, c, d, e, f = ortho.transform
    far_away = Raster(ortho.data, (a, b, c + 10_000, d, e, f), ortho.crs, ortho.nodata, ortho.path)
    with pytest.raises(InputError, match="test_data_rgb.tif: raster does not overlap the cloud"):
        sample_raster(tile, far_away, RGB)
