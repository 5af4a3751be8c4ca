"""The encoder and clusterer registries on real data: tokenisation, the contract every encoder and
clusterer keeps, weights, bad input, and (slow) that training learns something a probe can read."""

import json
from dataclasses import fields

import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.cluster import CLUSTERERS, ClusterParams, cluster, cluster_params, clusterer_settings
from gaussianfusion_core.encoders import ENCODERS, LEARNED, embed_cloud, encoder_params, get_encoder, training
from gaussianfusion_core.encoders.probe import probe_miou
from gaussianfusion_core.encoders.tokenise import tokenise
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from tests.conftest import IGN_LAZ, IGN_TILES

#: A budget small enough for the contract tests: a few steps on a few patches.
TINY = {"steps": 2, "batch_patches": 2, "patch_points": 128, "groups": 8, "group_points": 16, "width": 16}


@pytest.fixture(scope="module")
def tile():
    return read_cloud(IGN_LAZ)


@pytest.fixture(scope="module")
def corner(tile):
    """3,000 real points of the IGN tile (one corner) with their RGB, NIR and classes."""
    order = np.argsort(tile.xyz[:, 0] + tile.xyz[:, 1])
    return tile.select(np.sort(order[:3000]))


def _params(name, **extra):
    return encoder_params(name, **{**TINY, **({"heads": 2} if "heads" in _fields(name) else {}), **extra})


def _fields(name):
    from dataclasses import fields

    return {f.name for f in fields(ENCODERS[name].params)} if ENCODERS[name].learned else set()


def _embed(cloud, name, **extra):
    return embed_cloud(cloud, name, _params(name, **extra) if ENCODERS[name].learned else None)


def test_tokens_cover_every_point_and_each_group_is_its_centres_nearest_patch_points(tile):
    tokens = tokenise(tile.xyz, patch_points=256, groups=16, group_points=24)
    assert np.bincount(tokens.patches.ravel(), minlength=len(tile)).min() >= 1
    xyz = tile.xyz
    for patch in (0, len(tokens.patches) // 2, len(tokens.patches) - 1):
        points = xyz[tokens.patches[patch]]
        # the patch: its centre's 256 nearest points of the whole cloud, by brute force
        distance = np.linalg.norm(xyz - points[0], axis=1)
        assert np.sort(distance)[255] == pytest.approx(distance[tokens.patches[patch]].max())
        for group, centre in zip(tokens.groups[patch], tokens.group_centres[patch]):
            inside = np.linalg.norm(points - points[centre], axis=1)
            np.testing.assert_allclose(np.sort(inside[group]), np.sort(inside)[:24])
        # farthest point sampling: each centre is the patch point farthest from the earlier ones
        chosen = tokens.group_centres[patch]
        for step in range(1, len(chosen)):
            nearest = np.min(np.linalg.norm(points[:, None] - points[chosen[:step]][None], axis=2), axis=1)
            assert nearest[chosen[step]] == pytest.approx(nearest.max())


def test_neighbour_search_and_edgeconv_equal_their_plain_definitions():
    import torch
    import torch.nn.functional as F

    from gaussianfusion_core.encoders.base import knn_positions, neighbour_max
    from gaussianfusion_core.encoders.dgcnn import EdgeConv

    generator = torch.Generator().manual_seed(0)
    points = torch.randn(3, 50, 6, generator=generator)
    nearest = knn_positions(points, 7)
    brute = torch.cdist(points, points).argsort(dim=2)[..., :7]          # ties are improbable
    assert torch.equal(nearest.sort(dim=2).values, brute.sort(dim=2).values)
    edges = torch.stack([points[b][nearest[b]] for b in range(3)])      # (B, S, k, C) by plain indexing
    assert torch.equal(neighbour_max(points, nearest), edges.max(dim=2).values)
    torch.manual_seed(1)
    layer = EdgeConv(6, 5)
    # DGCNN's edge function, written out: h([x_i, x_j − x_i]) with one linear layer, LeakyReLU 0.2, max over j
    theta = torch.cat([layer.centre.weight, layer.neighbour.weight], dim=1)    # acts on [x_i, x_j − x_i]
    features = torch.cat([points[:, :, None].expand_as(edges), edges - points[:, :, None]], dim=-1)
    plain = F.leaky_relu(features @ theta.T + layer.centre.bias, 0.2).max(dim=2).values
    torch.testing.assert_close(layer(points, nearest), plain, rtol=1e-5, atol=1e-5)


def test_hybrid_geometric_scales_its_learned_columns_and_keeps_the_geometric_ones(corner):
    geometric = embed_cloud(corner, "geometric").embedding
    for weight in (0.0, 0.5):
        run = _embed(corner, "hybrid_geometric", learned_weight=weight)
        learned = [i for i, group in enumerate(run.embedding.groups) if group == "hybrid_geometric"]
        full = _embed(corner, "hybrid_geometric", learned_weight=1.0).embedding.values[:, learned]
        np.testing.assert_allclose(run.embedding.values[:, learned], weight * full, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(run.embedding.values[:, len(learned):], geometric.values)


@pytest.mark.parametrize("name", list(ENCODERS))
def test_every_encoder_embeds_every_point_the_same_way_for_the_same_seed(corner, name):
    first, again = _embed(corner, name), _embed(corner, name)
    values = first.embedding.values
    assert values.shape[0] == len(corner) and values.shape[1] >= 2 and np.isfinite(values).all()
    assert values.tobytes() == again.embedding.values.tobytes()
    if ENCODERS[name].learned:
        assert training.weights_bytes(first.trained) == training.weights_bytes(again.trained)
        other = _embed(corner, name, seed=1)
        assert training.weights_bytes(other.trained) != training.weights_bytes(first.trained)
        assert len(first.trained.card["loss"]) == TINY["steps"]


@pytest.mark.parametrize("name", list(ENCODERS))
def test_every_encoder_handles_constant_nan_and_missing_attributes(corner, name):
    constant = corner.with_attrs(red=np.full(len(corner), 0.5, np.float32),
                                 tau=np.full(len(corner), np.nan, np.float32))
    xyz_only = PointCloud(corner.xyz, corner.origin, corner.crs, {})
    for cloud in (constant, xyz_only):
        values = _embed(cloud, name).embedding.values
        assert values.shape[0] == len(cloud) and np.isfinite(values).all()


@pytest.mark.parametrize("name", LEARNED)
def test_a_cloud_smaller_than_a_group_still_embeds_and_three_points_are_refused(corner, name):
    small = corner.select(np.arange(10))
    assert np.isfinite(_embed(small, name).embedding.values).all()
    with pytest.raises(InputError, match="too small to tokenise"):
        _embed(corner.select(np.arange(3)), name)


@pytest.mark.parametrize("method", list(CLUSTERERS))
def test_every_clusterer_labels_every_point_the_same_way_and_constant_features_form_one_cluster(tile, method):
    features = embed_cloud(tile, "geometric").embedding.values[:8000]
    xyz = tile.xyz[:8000]
    params = ClusterParams(method=method, sample_size=3000, seed=3)
    labels = cluster(features, xyz, params).labels
    assert labels.shape == (8000,) and labels.max() >= 1
    np.testing.assert_array_equal(labels, cluster(features, xyz, params).labels)
    constant = cluster(np.ones((500, 4), np.float32), xyz[:500], params)
    assert constant.clusters == 1 and (constant.labels == 0).all()


def test_every_clusterer_has_a_parameters_dataclass_whose_constraints_are_checked():
    for name, spec in CLUSTERERS.items():
        assert isinstance(ClusterParams(method=name).settings, spec.params)
        field = fields(spec.params)[0]
        with pytest.raises(InputError, match=f"{field.name} must be"):
            clusterer_settings(name, {field.name: -1})
    with pytest.raises(InputError, match=r"unknown clusterer 'kmedoids' \(use kmeans, dbscan, hdbscan\)"):
        cluster_params("kmedoids")
    with pytest.raises(InputError, match="unknown parameter 'eps' of clusterer 'kmeans'"):
        cluster_params("kmeans", eps=0.3)
    assert cluster_params("dbscan", eps=0.3, sample_size=99).settings.eps == 0.3


@pytest.mark.parametrize("method", list(CLUSTERERS))
def test_a_wide_embedding_is_clustered_on_its_principal_components_as_sklearn_computes_them(tile, method):
    from sklearn.decomposition import PCA

    wide = _embed(tile.select(np.arange(6000)), "pointnet").embedding.values      # 256 columns
    xyz = tile.xyz[:6000]
    params = cluster_params(method, sample_size=2000, seed=5, reduce_dims=8)
    reduced = cluster(wide, xyz, params)
    sample = np.sort(np.random.default_rng(5).choice(6000, 2000, replace=False))
    by_hand = PCA(8, random_state=5).fit(wide[sample]).transform(wide).astype(np.float32)
    direct = cluster(by_hand, xyz, cluster_params(method, sample_size=2000, seed=5, reduce_dims=0))
    assert reduced.chosen["reduced_dims"] == 8 and 0 < reduced.chosen["reduced_variance"] <= 1
    np.testing.assert_array_equal(reduced.labels, direct.labels)
    narrow = cluster(wide[:, :8], xyz, params)
    assert "reduced_dims" not in narrow.chosen  # no wider than reduce_dims: left as it is


def test_weights_round_trip_through_safetensors_and_bad_files_name_themselves(corner, tmp_path):
    run = _embed(corner, "point_mae")
    path = tmp_path / "model.safetensors"
    path.write_bytes(training.weights_bytes(run.trained))
    again = embed_cloud(corner, "point_mae", weights=path)
    assert again.embedding.values.tobytes() == run.embedding.values.tobytes()
    assert "training" not in again.seconds
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(path.read_bytes()[:500])
    with pytest.raises(InputError, match="truncated.safetensors: not a readable safetensors"):
        embed_cloud(corner, "point_mae", weights=truncated)
    with pytest.raises(InputError, match="holds weights of encoder 'point_mae', not 'dgcnn'"):
        embed_cloud(corner, "dgcnn", weights=path)
    card = json.loads(training.card_bytes(run.trained))
    assert card["params"]["mask_ratio"] == 0.6 and card["input_columns"][:3] == ["x", "y", "z"]


def test_unknown_encoder_and_bad_parameters_are_one_clear_line():
    with pytest.raises(InputError, match=r"unknown encoder 'pointnet3' \(use raw, geometric, "):
        get_encoder("pointnet3")
    with pytest.raises(InputError, match="mask_ratio must be a float in"):
        encoder_params("point_mae", mask_ratio=1.5)
    with pytest.raises(InputError, match="unknown parameter 'depht' of encoder 'point_mae'"):
        encoder_params("point_mae", {"depht": 3})


def test_manifest_encoders_table_is_validated_against_the_registry(flights_root):
    from gaussianfusion_core.flight import encoder_fingerprint, load_manifest

    path = flights_root / "ign-77055-627760" / "flight.toml"
    text = path.read_text()
    manifest = load_manifest(path)
    assert manifest.params("encoders").enabled == ("hybrid_geometric",)
    assert manifest.params("encoders").params("pointnet").steps == 60
    before = {name: encoder_fingerprint(manifest, name) for name in LEARNED}
    path.write_text(text.replace("[encoders.pointnet]\nsteps = 60", "[encoders.pointnet]\nsteps = 61"))
    after = {name: encoder_fingerprint(load_manifest(path), name) for name in LEARNED}
    assert [name for name in LEARNED if before[name] != after[name]] == ["pointnet"]
    for old, new, message in [
        ('enabled = ["hybrid_geometric"]', 'enabled = ["pointnet", "geometric"]',
         "'geometric' is not a learned encoder"),
        ('enabled = ["hybrid_geometric"]', 'enabled = ["pointnot"]', "unknown encoder 'pointnot'"),
        ("[encoders.pointnet]\nsteps = 60", '[encoders.pointnet]\nsteps = "many"', r"\[encoders.pointnet\] steps must be"),
        ("[encoders.pointnet]\nsteps = 60", "[encoders.pointnet]\nlayers = 3", "unknown parameter 'layers'"),
    ]:
        path.write_text(text.replace(old, new))
        with pytest.raises(InputError, match=message):
            load_manifest(path)


def test_embed_command_writes_one_row_per_point_and_prints_the_json_summary(corner, tmp_path, capsys):
    import pandas as pd

    from gaussianfusion_assets.cli import main
    from gaussianfusion_core.io import write_las

    cloud = write_las(corner, tmp_path / "corner.laz")
    out = tmp_path / "embedding.parquet"
    assert main(["embed", str(cloud), "--encoder", "pointnet", "-o", str(out), "--steps", "3", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {k: summary[k] for k in ("encoder", "points", "steps", "device")} == {
        "encoder": "pointnet", "points": 3000, "steps": 3, "device": "cpu"}
    assert summary["loss_first"] > 0 and summary["seconds"] > 0
    assert pd.read_parquet(out).shape == (3000, summary["dims"])
    assert out.with_suffix(".safetensors").is_file() and out.with_suffix(".model.json").is_file()
    assert main(["embed", str(cloud), "--encoder", "pointnot", "-o", str(out)]) == 2
    assert "unknown encoder 'pointnot'" in capsys.readouterr().err


#: Steps of the probe test's training: the budget `benchmarks/encoders.py` reports with.
PROBE_STEPS = 120
#: (tile, encoder) pairs measured below the +0.05 target by `python benchmarks/encoders.py`
#: (the same functions, seeds and budget, so the same figures): expected to fail, strictly, so that
#: an encoder which starts meeting the target shows up as an unexpected pass. They are also marked
#: ``below_target``: `make test-slow` (and so CI) leaves them out — each costs about a minute and
#: says only what the benchmark says — and `make test-below-target` runs them.
#: 77050_627755 pointnet met it at issue 10's close and missed it by 0.001 at stop 24 (probe mIoU
#: 0.513 trained against 0.464 untrained), with the packages pip resolved that day; since the probe
#: runs on one BLAS thread (stop 38: ``threads.blas_threads``) it meets it (0.522 against 0.464), and
#: so does 77055_627755 pointnet (0.402 against 0.344).
BELOW_TARGET: set[tuple[str, str]] = {
    ('77050_627755', 'hybrid'),
    ('77050_627755', 'hybrid_geometric'),
    ('77050_627755', 'point_bert'),
    ('77050_627755', 'point_mae'),
    ('77050_627755', 'pointnet2'),
    ('77050_627760', 'dgcnn'),
    ('77050_627760', 'hybrid'),
    ('77050_627760', 'hybrid_geometric'),
    ('77050_627760', 'point_bert'),
    ('77050_627760', 'point_mae'),
    ('77050_627760', 'pointnet'),
    ('77050_627760', 'pointnet2'),
    ('77055_627755', 'dgcnn'),
    ('77055_627755', 'hybrid'),
    ('77055_627755', 'hybrid_geometric'),
    ('77055_627755', 'point_bert'),
    ('77055_627755', 'point_mae'),
    ('77055_627755', 'pointnet2'),
    ('77055_627760', 'hybrid'),
    ('77055_627760', 'hybrid_geometric'),
    ('77055_627760', 'point_bert'),
    ('77055_627760', 'point_mae'),
}


def _probe_cases():
    for tile_path in IGN_TILES:
        for name in LEARNED:
            below = (tile_path.name[10:22], name) in BELOW_TARGET
            marks = [pytest.mark.xfail(strict=True, reason="measured below +0.05 mIoU (closing note of issue 10)"),
                     pytest.mark.below_target] if below else []
            yield pytest.param(tile_path, name, marks=marks, id=f"{tile_path.name[10:22]}-{name}")


@pytest.mark.slow
@pytest.mark.parametrize("tile_path, name", list(_probe_cases()))
def test_training_learns_a_probe_reads_more_classes_than_from_the_same_encoder_untrained(tile_path, name):
    """Logistic-regression probe, spatially blocked folds, ASPRS classes 2–6; +0.05 mIoU or more."""
    cloud = read_cloud(tile_path)
    params = encoder_params(name, steps=PROBE_STEPS)
    trained = embed_cloud(cloud, name, params)
    untrained = embed_cloud(cloud, name, trained=training.train(get_encoder(name), params, cloud, steps=0))
    classes = cloud.attrs["classification"]
    learned = probe_miou(trained.embedding.values, cloud.xyz, classes)
    baseline = probe_miou(untrained.embedding.values, cloud.xyz, classes)
    print(f"{tile_path.name} {name}: probe mIoU trained {learned:.3f}, untrained {baseline:.3f}")
    assert learned >= baseline + 0.05
