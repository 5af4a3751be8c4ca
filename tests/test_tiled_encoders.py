"""Learned encoders tile by tile (``tiled_encoders``) on the IGN fixture flight: 60,653 real LiDAR
points with its orthophotos' colours (``fuse_tiles``), in 9 tiles of 25 m with 20 m halos. The
training on every tile against ``training.train`` on the whole cloud; each tile's embedding on
tile + halo against the whole cloud embedded in one piece under the same local tokenisation, at
every point and at the points within one halo of a tile border; the seeded sample of tiles; a
halo narrower than the tokenisation's reach refused."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gaussianfusion_core.encoders import encoder_params, get_encoder, learned_embedding, training
from gaussianfusion_core.encoders.tokenise import local_tokens
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import embed
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.integrate import raster_sources
from gaussianfusion_core.io.las_tiles import load_tiled, tile_las
from gaussianfusion_core.tiled_encoders import embed_learned_tiles, train_on_tiles, training_tiles
from gaussianfusion_core.tiled_stages import POINT_COLUMN, fuse_tiles, load_tiled_embedding, load_tiled_fusion
from tests.conftest import FLIGHTS
from tests.test_tiled_stages import IGN_LAZ

IGN = FLIGHTS / "ign-77055-627760"
SIZE, HALO = 25.0, 20.0
#: A small model and patches of 64 points: a training of a few seconds, a tokenisation reach under the halo.
SMALL = {"steps": 5, "patch_points": 64, "groups": 16, "group_points": 16}


def _fused(root, halo):
    manifest = load_manifest(IGN)
    tile_las(IGN_LAZ, root / "tiles", SIZE, halo)
    fuse_tiles(root / "tiles", root / "fused", raster_sources(manifest), "bilinear", manifest.crs)
    return root / "tiles", root / "fused"


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    """The LiDAR's tiles and their fused cloud (the flight's orthophotos)."""
    return _fused(tmp_path_factory.mktemp("tiled-encoders"), HALO)


def whole_embedding(fused_folder, trained, record, descriptors=None):
    """The tiled fused cloud read whole and embedded in one piece under the local tokenisation
    (the learned group standardised over the cloud, as ``embed_cloud`` does; the geometric
    descriptors beside for ``hybrid_geometric``); and the cloud."""
    _, cloud, numbers = load_tiled_fusion(fused_folder)
    params = trained.params
    tokens = local_tokens(cloud.xyz, numbers, params.patch_points, params.groups, params.group_points,
                          record.cell, record.radius)
    values = learned_embedding(record.encoder, training.embed_points(trained, cloud, tokens, moments=record.moments)).values
    if trained.spec.with_geometric:
        values = np.concatenate([values * np.float32(params.learned_weight),
                                 embed(cloud, "geometric", descriptors).values], axis=1)
    return values, cloud


def test_training_on_every_tile_gives_the_weights_of_the_whole_clouds_training(fused):
    """With a sample as large as the cloud, the weights are ``training.train``'s on the whole
    fused cloud, byte for byte, and the record names every tile."""
    _, fused_folder = fused
    params = encoder_params("pointnet", **SMALL)
    trained, record = train_on_tiles(fused_folder, "pointnet", params, 10 ** 6)
    _, whole, _ = load_tiled_fusion(fused_folder)
    expected = training.train(get_encoder("pointnet"), params, whole)
    assert training.weights_bytes(trained) == training.weights_bytes(expected)
    assert record.points == len(whole) and record.tiles == tuple(entry.tile for entry in load_tiled(fused_folder).tiles)
    assert record.inputs == tuple(training.input_columns(whole))


@pytest.mark.parametrize("encoder", ["pointnet", "dgcnn", "point_mae"])
def test_a_learned_embedding_tile_by_tile_is_the_whole_clouds_under_the_local_tokenisation(tmp_path, fused, encoder):
    """Every point's embedding, and those of the points within one halo of a tile border, equal
    the whole cloud's embedded in one piece (float tolerance), with the tokenisation's reach
    under the halo: a tile + halo lacks points the whole has, and no seam shows."""
    lidar_tiles, fused_folder = fused
    trained, record = train_on_tiles(fused_folder, encoder, encoder_params(encoder, **SMALL), 10 ** 6)
    assert record.reach < HALO
    made = embed_learned_tiles(lidar_tiles, fused_folder, tmp_path / "embedding", training.weights_bytes(trained),
                               record)
    index, table = load_tiled_embedding(tmp_path / "embedding")
    expected, whole = whole_embedding(fused_folder, trained, record)
    np.testing.assert_array_equal(table[POINT_COLUMN].to_numpy(), np.arange(len(whole)))
    values = table.drop(columns=POINT_COLUMN).to_numpy()
    assert index.names == tuple(f"{encoder}_{i}" for i in range(trained.model.dims)) and made.points == len(whole)
    near_border = load_tiled(lidar_tiles).grid.distance_to_edge(whole.xyz[:, :2]) < HALO
    assert near_border.sum() > len(whole) / 2
    np.testing.assert_allclose(values[near_border], expected[near_border], rtol=0, atol=1e-5)
    np.testing.assert_allclose(values, expected, rtol=0, atol=1e-5)
    assert (expected.std(axis=0) > 1e-3).all()   # every column varies: the comparison is not of zeros


@pytest.mark.slow   # 13 s: the default suite keeps under its 10 minutes
def test_hybrid_geometric_tile_by_tile_puts_the_flights_descriptors_beside_the_learned_features(tmp_path):
    """``hybrid_geometric`` on 25 m tiles with the ground's 31 m reach as halo: its learned group
    scaled by ``learned_weight`` and the geometric descriptors beside, as the whole cloud's."""
    lidar_tiles, fused_folder = _fused(tmp_path, 31.0)
    params = encoder_params("hybrid_geometric", steps=2, patch_points=32, groups=8, group_points=8, width=16)
    trained, record = train_on_tiles(fused_folder, "hybrid_geometric", params, 10 ** 6)
    descriptors = load_manifest(IGN).params("embeddings")
    embed_learned_tiles(lidar_tiles, fused_folder, tmp_path / "embedding", training.weights_bytes(trained), record,
                        descriptors)
    index, table = load_tiled_embedding(tmp_path / "embedding")
    expected, _ = whole_embedding(fused_folder, trained, record, descriptors)
    assert index.groups.count("hybrid_geometric") == trained.model.dims and "geometric" not in index.groups
    np.testing.assert_allclose(table.drop(columns=POINT_COLUMN).to_numpy(), expected, rtol=0, atol=1e-5)


def test_the_training_sample_is_whole_tiles_drawn_by_its_seed(fused):
    """Tiles in the seed's order until they hold the sample's points: no fewer, and the last
    drawn one needed; the same seed draws the same tiles, the trained record says which."""
    _, fused_folder = fused
    tiled = load_tiled(fused_folder)
    held = {entry.tile: entry.interior for entry in tiled.tiles}
    drawn = {seed: training_tiles(tiled, 20_000, seed) for seed in range(6)}
    for seed, tiles in drawn.items():
        assert sum(held[tile] for tile in tiles) >= 20_000
        order = [tiled.tiles[i].tile for i in np.random.default_rng(seed).permutation(len(tiled.tiles))]
        assert set(order[:len(tiles)]) == set(tiles) and sum(held[tile] for tile in order[:len(tiles) - 1]) < 20_000
    assert len(set(drawn.values())) > 1 and training_tiles(tiled, 20_000, 3) == drawn[3]
    _, record = train_on_tiles(fused_folder, "pointnet", encoder_params("pointnet", **SMALL, seed=3), 20_000)
    assert record.tiles == drawn[3] and record.points == sum(held[tile] for tile in drawn[3])


def test_a_halo_narrower_than_the_tokenisations_reach_is_refused_in_one_line(tmp_path, fused):
    """Patches reaching as far as the 20 m halo (their reach is three times that): one line naming
    the tiles' index and the reach, and no folder."""
    lidar_tiles, fused_folder = fused
    trained, record = train_on_tiles(fused_folder, "pointnet", encoder_params("pointnet", **SMALL), 10 ** 6)
    wide = replace(record, radius=HALO)
    assert wide.reach > HALO
    with pytest.raises(InputError, match=r"tiles\.json: the tiles' halo \(20\) is narrower than the reach of "
                                         r"pointnet's patches") as error:
        embed_learned_tiles(lidar_tiles, fused_folder, tmp_path / "embedding", training.weights_bytes(trained), wide)
    assert "\n" not in str(error.value) and not (tmp_path / "embedding").exists()


def test_embedding_only_some_points_gives_their_rows_of_the_whole_embedding(fused):
    """``embed_points(at=…)`` (what a tile asks for its own points) runs only the patches holding
    them, and gives exactly their rows of the embedding of every point."""
    _, fused_folder = fused
    trained, record = train_on_tiles(fused_folder, "pointnet", encoder_params("pointnet", **SMALL), 10 ** 6)
    _, cloud, numbers = load_tiled_fusion(fused_folder)
    tokens = local_tokens(cloud.xyz, numbers, 64, 16, 16, record.cell, record.radius)
    chosen = np.flatnonzero(cloud.xyz[:, 0] < np.median(cloud.xyz[:, 0]))
    every = training.embed_points(trained, cloud, tokens)
    np.testing.assert_allclose(training.embed_points(trained, cloud, tokens, at=chosen), every[chosen], rtol=0, atol=1e-6)


@pytest.mark.slow   # 14 s
def test_the_embed_command_trains_on_tiles_embeds_them_and_loads_its_weights_again(tmp_path, fused, capsys):
    """``gaussianfusion embed TILES --encoder pointnet --fused FUSED --steps 5 --patch-points 64 -o
    OUT --json``: the model trained on the sample (every tile here) is ``train_on_tiles``' byte for
    byte, written beside OUT with its record; OUT is ``embed_learned_tiles``' embedding;
    ``--weights`` embeds again with them; without ``--fused`` it is one line, exit 2, and no folder."""
    import json

    from gaussianfusion_assets.cli import main

    lidar_tiles, fused_folder = fused
    args = ["embed", str(lidar_tiles), "--encoder", "pointnet", "--fused", str(fused_folder), "--json"]
    assert main([*args, "--steps", "5", "--patch-points", "64", "-o", str(tmp_path / "out")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert main([*args, "--weights", str(tmp_path / "out.safetensors"), "-o", str(tmp_path / "again")]) == 0
    capsys.readouterr()
    trained, record = train_on_tiles(fused_folder, "pointnet", encoder_params("pointnet", steps=5, patch_points=64),
                                     500_000)
    assert (tmp_path / "out.safetensors").read_bytes() == training.weights_bytes(trained)
    assert summary["sample_points"] == record.points and summary["dims"] == trained.model.dims
    embed_learned_tiles(lidar_tiles, fused_folder, tmp_path / "expected", training.weights_bytes(trained), record)
    expected = load_tiled_embedding(tmp_path / "expected")[1].to_numpy()
    for made in ("out", "again"):
        np.testing.assert_array_equal(load_tiled_embedding(tmp_path / made)[1].to_numpy(), expected)
    assert main(["embed", str(lidar_tiles), "--encoder", "pointnet", "-o", str(tmp_path / "none")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "give --fused FOLDER" in error[0] and not (tmp_path / "none").exists()
