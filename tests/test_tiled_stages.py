"""Stages tile by tile on the IGN fixture tile (60,653 real points): the descriptors of a tiled
file against those of the whole file read at once, point for point, at the tile borders too."""

from __future__ import annotations

import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import DescriptorParams, embed
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.io.las_tiles import tile_las
from gaussianfusion_core.tiled_stages import POINT_COLUMN, embed_tiles, load_tiled_embedding
from tests.conftest import FLIGHTS

IGN_LAZ = FLIGHTS / "ign-77055-627760" / "test_data_77055_627760_LA93_IGN69.laz"
#: A ground window of 6 m on 1 m cells reaches 7 m: 15 m tiles with 8 m halos.
PARAMS = DescriptorParams(ground_cell=1.0, ground_window=6.0)
SIZE, HALO = 15.0, 8.0


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiled-stages") / "tiles"
    return folder, tile_las(IGN_LAZ, folder, SIZE, HALO, chunk_points=20_000)


def ambiguous_neighbourhoods(cloud) -> np.ndarray:
    """(N,) bool: points whose k nearest neighbours are not one set at some scale k — the k-th and
    the (k+1)-th lie at the same float32 distance, so which one a KD-tree returns depends on the
    tree (the whole's, or a tile's). The coordinates as the descriptors take them: float32 from the
    mean."""
    import pgeof

    xyz = (cloud.xyz - cloud.xyz.mean(axis=0)).astype(np.float32)
    squared = pgeof.knn_search(xyz, xyz, max(PARAMS.scales) + 1)[1]
    return np.any([squared[:, k - 1] == squared[:, k] for k in PARAMS.scales], axis=0)


@pytest.mark.parametrize("encoder", ["raw", "geometric"])
def test_tiled_descriptors_equal_the_whole_files_point_for_point_and_along_tile_borders(tmp_path, tiles, encoder):
    """Equal within float32 rounding (1e-4 in standardised units), except at the few points whose
    neighbourhoods are ambiguous (a tie at a scale's k-th distance: 64 of 60,653 here)."""
    folder, tiled = tiles
    whole = read_cloud(IGN_LAZ)
    expected = embed(whole, encoder, PARAMS)
    written = embed_tiles(folder, tmp_path / "embedding", encoder, PARAMS)
    index, table = load_tiled_embedding(tmp_path / "embedding")
    assert index == written and len(tiled.tiles) > 9 and written.points == len(whole)
    np.testing.assert_array_equal(table[POINT_COLUMN].to_numpy(), np.arange(len(whole)))   # every point once
    assert index.names == expected.names and index.groups == expected.groups
    values = table[list(index.names)].to_numpy()
    near_border = tiled.grid.distance_to_edge(whole.xyz[:, :2]) < 1.0   # where a seam would show
    assert near_border.sum() > 5000
    kept = ~ambiguous_neighbourhoods(whole) if encoder == "geometric" else np.ones(len(whole), dtype=bool)
    assert kept.mean() > 0.998
    np.testing.assert_allclose(values[kept], expected.values[kept], rtol=0, atol=1e-4)
    np.testing.assert_allclose(values[kept & near_border], expected.values[kept & near_border], rtol=0, atol=1e-4)


def test_a_halo_narrower_than_the_grounds_reach_is_refused_before_any_work(tmp_path, tiles):
    folder, _ = tiles
    with pytest.raises(InputError, match=r"halo \(8\) is narrower than the ground's reach \(31"):
        embed_tiles(folder, tmp_path / "embedding", "geometric", DescriptorParams())
    assert not (tmp_path / "embedding").exists() and list(tmp_path.iterdir()) == []


def test_a_halo_narrower_than_the_neighbourhoods_is_refused_naming_the_tile(tmp_path):
    """Tiles of 15 m with 1 m halos: the 60 nearest neighbours of points near a border reach
    farther than 1 m (a ground window of 0 cells needs no halo of its own)."""
    folder = tmp_path / "tiles"
    tile_las(IGN_LAZ, folder, SIZE, 1.0)
    with pytest.raises(InputError, match=r"tile \d+: \d+ points have their 60 nearest neighbours farther than the "
                                         r"halo reaches .* away; halo 1\)"):
        embed_tiles(folder, tmp_path / "embedding", "geometric", DescriptorParams(ground_cell=0.5, ground_window=0.25))
    assert not (tmp_path / "embedding").exists()


def test_the_embed_command_embeds_a_folder_of_tiles_and_refuses_a_learned_encoder_in_one_line(tmp_path, capsys):
    import json

    from gaussianfusion_assets.cli import main

    assert main(["tile", str(IGN_LAZ), "-o", str(tmp_path / "tiles"), "--size", "25", "--halo", "32"]) == 0
    capsys.readouterr()
    assert main(["embed", str(tmp_path / "tiles"), "--encoder", "geometric", "-o", str(tmp_path / "out"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    index, table = load_tiled_embedding(tmp_path / "out")
    assert summary["points"] == len(table) == len(read_cloud(IGN_LAZ)) and summary["tiles"] == len(index.tiles) > 1
    whole = read_cloud(IGN_LAZ)
    kept = ~ambiguous_neighbourhoods(whole)
    np.testing.assert_allclose(table[list(index.names)].to_numpy()[kept], embed(whole, "geometric").values[kept],
                               rtol=0, atol=1e-4)
    assert main(["embed", str(tmp_path / "tiles"), "--encoder", "pointnet", "-o", str(tmp_path / "other")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "unknown encoder 'pointnet' for tiles (use raw, geometric)" in error[0]
    assert not (tmp_path / "other").exists()
