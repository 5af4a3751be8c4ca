"""UMAP and t-SNE views of a real embedding: shapes, determinism, the figure."""

import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import embed
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.project import ProjectionParams, project, projection_figure
from tests.conftest import IGN_LAZ


def test_projections_are_the_views_asked_2d_and_3d_seeded_and_drawn():
    tile = read_cloud(IGN_LAZ)
    features = embed(tile, "geometric").values
    params = ProjectionParams(sample_size=300, views=("tsne_3d", "umap_2d", "tsne_2d", "umap_3d"))
    first, second = project(features, params), project(features, params)
    assert {name: view.shape for name, view in first.views.items()} == {
        "umap_2d": (300, 2), "tsne_2d": (300, 2), "umap_3d": (300, 3), "tsne_3d": (300, 3)}
    default = project(features, ProjectionParams(sample_size=300))
    assert list(default.views) == ["umap_2d", "umap_3d", "tsne_2d"]   # t-SNE in 3D only when asked
    np.testing.assert_array_equal(default.views["tsne_2d"], first.views["tsne_2d"])
    for name in first.views:
        np.testing.assert_array_equal(first.views[name], second.views[name], err_msg=name)
    png = projection_figure(first, {"class": tile.attrs["classification"].astype(np.int32),
                                    "height": tile.xyz[:, 2]}, "IGN tile")
    assert png.startswith(b"\x89PNG") and len(png) > 20_000
    with pytest.raises(InputError, match="at least 5 points"):
        project(features[:3])
    with pytest.raises(InputError, match="views must be distinct values among umap_2d"):
        ProjectionParams(views=("umap_4d",))


def test_umap_from_the_shared_neighbour_graph_keeps_neighbourhoods_as_umaps_own_graph_does():
    """The graph both UMAP views start from is the exact one (scikit-learn's brute-force search),
    and the views keep each point's 15 neighbours as well as UMAP given only the data does
    (trustworthiness within 0.01)."""
    import umap
    from sklearn.manifold import trustworthiness
    from sklearn.neighbors import NearestNeighbors

    from gaussianfusion_core.project import nearest_neighbour_graph

    features = embed(read_cloud(IGN_LAZ), "geometric").values
    params = ProjectionParams(sample_size=600, views=("umap_2d",))
    projections = project(features, params)
    data = features[projections.sample].astype(np.float32)
    indices, distances = nearest_neighbour_graph(data, 15)
    brute_distances, _ = NearestNeighbors(n_neighbors=15, algorithm="brute").fit(data).kneighbors(data)
    np.testing.assert_allclose(distances, brute_distances, rtol=1e-5, atol=1e-5)
    assert (indices[:, 0] == np.arange(len(data))).all()
    own = umap.UMAP(n_neighbors=15, min_dist=0.1, random_state=42, n_jobs=1,
                    compatibility_layout=True).fit_transform(data)
    ours = trustworthiness(data, projections.views["umap_2d"], n_neighbors=15)
    assert ours > 0.9 and ours >= trustworthiness(data, own, n_neighbors=15) - 0.01
