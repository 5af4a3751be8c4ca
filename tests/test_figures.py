"""Plan views: each pixel shows the highest point that falls in it (checked against a plain loop
over the pixels of a real tile), a sparse cloud's points fill their spacing, an empty cloud draws."""

import io

import numpy as np
from PIL import Image

from gaussianfusion_core.figures import plan_view_png, top_points
from gaussianfusion_core.io import read_cloud
from tests.conftest import IGN_LAZ


def test_each_pixel_of_a_plan_view_shows_the_highest_point_in_it():
    tile = read_cloud(IGN_LAZ)
    x, y, z = tile.xyz.T
    low, high = tile.xyz[:, :2].min(axis=0), tile.xyz[:, :2].max(axis=0)
    top = top_points(x, y, z, low, high, 200)   # 60,653 points over 200 × 200 px: no growing
    rows, cols = top.shape
    assert max(rows, cols) == 200
    col = np.clip(((x - low[0]) / (high[0] - low[0]) * cols).astype(int), 0, cols - 1)
    row = np.clip(((y - low[1]) / (high[1] - low[1]) * rows).astype(int), 0, rows - 1)
    highest = {}
    for index in range(len(z)):   # the definition, point by point
        pixel = (row[index], col[index])
        if pixel not in highest or z[index] > z[highest[pixel]]:
            highest[pixel] = index
    expected = np.full((rows, cols), -1)
    for (r, c), index in highest.items():
        expected[r, c] = index
    assert (z[top[top >= 0]] == z[expected[top >= 0]]).all() and ((top >= 0) == (expected >= 0)).all()


def test_a_sparse_clouds_points_fill_their_spacing_and_an_empty_cloud_draws():
    tile = read_cloud(IGN_LAZ)
    sparse = tile.subsample(500, 0)
    x, y, z = sparse.xyz.T
    low, high = sparse.xyz[:, :2].min(axis=0), sparse.xyz[:, :2].max(axis=0)
    top = top_points(x, y, z, low, high, 300)
    assert (top >= 0).mean() > 10 * 500 / top.size   # grown squares, not 500 single pixels
    for cloud in (tile, tile.select(np.zeros(0, dtype=np.intp))):
        with Image.open(io.BytesIO(plan_view_png(cloud, "IGN tile", attributes=["classification"]))) as image:
            assert image.size[0] > 400
