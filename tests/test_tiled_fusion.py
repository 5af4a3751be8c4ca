"""The fusion tile by tile on the IGN fixture flight (60,653 real LiDAR points, its RGB and infrared
orthophotos): the tiled fused cloud against the whole cloud's fusion, point for point and along the
tile borders, and its virtual point cloud against the tiles' own files."""

from __future__ import annotations

from dataclasses import replace

import laspy
import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.integrate import fuse, raster_sources
from gaussianfusion_core.io import read_cloud, read_las, read_raster, write_las
from gaussianfusion_core.io.las_tiles import tile_las
from gaussianfusion_core.tiled_stages import FUSION_VPC, fuse_tiles, load_tiled_fusion
from gaussianfusion_core.transfer import sample_raster
from tests.conftest import FLIGHTS
from tests.test_tiled_stages import HALO, IGN_LAZ, SIZE, ambiguous_spatial_neighbourhoods

IGN = FLIGHTS / "ign-77055-627760"


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiled-fusion") / "tiles"
    return folder, tile_las(IGN_LAZ, folder, SIZE, HALO, chunk_points=20_000)


@pytest.mark.parametrize("sampling", ["nearest", "bilinear"])
def test_tiled_fusion_equals_the_whole_clouds_point_for_point_and_along_tile_borders(tmp_path, tiles, sampling):
    """The whole cloud's fused product (``fuse``, written as the fused_cloud asset writes it, LAZ
    1.4) against the tiles' files: the LiDAR's own fields, the modality mask and the orthophotos'
    bands identical (each tile reads only its window of the rasters), the confidence within 1e-6,
    the normals within 1e-5 but where a point's 20 nearest neighbours tie."""
    folder, tiled = tiles
    manifest = load_manifest(IGN)
    params = replace(manifest.params("fused_cloud"), sampling=sampling)
    whole = read_las(write_las(fuse(manifest, {"lidar": read_cloud(IGN_LAZ)}, params), tmp_path / "whole.laz",
                               las14=True))
    written = fuse_tiles(folder, tmp_path / "fused", raster_sources(manifest), sampling, manifest.crs)
    fusion, fused, numbers = load_tiled_fusion(tmp_path / "fused")
    assert fusion == written and fusion.points == len(whole) and len(fusion.tiles) > 9
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))   # every point once
    assert sorted(fused.attrs) == sorted(whole.attrs)
    np.testing.assert_array_equal(fused.xyz, whole.xyz)
    near_border = tiled.grid.distance_to_edge(whole.xyz[:, :2]) < 1.0   # where a seam would show
    assert near_border.sum() > 5000
    tied = ambiguous_spatial_neighbourhoods(whole.xyz, 20)
    for name, values in whole.attrs.items():
        got = fused.attrs[name]
        if name.startswith("normal_"):
            np.testing.assert_allclose(got[~tied], values[~tied], rtol=0, atol=1e-5, err_msg=name)
        elif name == "confidence":
            np.testing.assert_allclose(got, values, rtol=0, atol=1e-6, err_msg=name)
            np.testing.assert_allclose(got[near_border], values[near_border], rtol=0, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(got, values, err_msg=name)
    lidar = read_cloud(IGN_LAZ)
    assert fusion.known == tuple(int((sample_raster(lidar, read_raster(entry.path), entry.bands, sampling).confidence
                                      > 0).sum()) for entry in manifest.inputs["rgb"].rasters)
    assert min(fusion.known) > 0.99 * len(whole) and (whole.attrs["source_modality"] == 3).mean() > 0.99


def test_the_fused_tiles_virtual_point_cloud_lists_each_tiles_file_with_its_count_bounds_and_crs(tmp_path, tiles):
    """Against PDAL wrench's VPC specification (the fields its reader requires) and laspy's reading
    of each file: every point in exactly one listed file, each file's box holding its points, in
    the file's CRS and (through pyproj) in WGS 84."""
    import json

    from pyproj import CRS, Transformer

    folder, _ = tiles
    manifest = load_manifest(IGN)
    fusion = fuse_tiles(folder, tmp_path / "fused", raster_sources(manifest), crs=manifest.crs)
    document = json.loads((tmp_path / "fused" / FUSION_VPC).read_text())
    assert document["type"] == "FeatureCollection" and len(document["features"]) == len(fusion.tiles)
    total = 0
    for item in document["features"]:
        assert item["type"] == "Feature" and item["stac_version"] == "1.0.0"
        assert isinstance(item["assets"], dict) and isinstance(item["properties"], dict)
        href = item["assets"]["data"]["href"]
        assert href.startswith("./") and item["assets"]["data"]["roles"] == ["data"]
        las = laspy.read(tmp_path / "fused" / href)
        xyz = np.column_stack([las.x, las.y, las.z])
        properties = item["properties"]
        assert properties["pc:count"] == len(xyz)
        total += len(xyz)
        low, high = np.array(properties["proj:bbox"][:3]), np.array(properties["proj:bbox"][3:])
        assert (xyz >= low - 1e-6).all() and (xyz <= high + 1e-6).all()
        assert CRS.from_wkt(properties["proj:wkt2"]) == CRS.from_wkt(las.header.parse_crs().to_wkt())
        lon, lat = Transformer.from_crs(CRS.from_wkt(properties["proj:wkt2"]), "EPSG:4326",
                                        always_xy=True).transform(xyz[:, 0], xyz[:, 1])
        west, south, _, east, north, _ = item["bbox"]
        assert (lon >= west - 1e-9).all() and (lon <= east + 1e-9).all()
        assert (lat >= south - 1e-9).all() and (lat <= north + 1e-9).all()
        assert {"X", "red", "nir", "confidence"} <= {schema["name"] for schema in properties["pc:schemas"]}
    assert total == fusion.points


def test_a_raster_that_misses_every_tile_fails_the_fusion_naming_it_and_leaves_no_folder(tmp_path, tiles):
    """The whole cloud's fusion refuses a raster that does not overlap the cloud; so do the tiles
    (each tile alone may miss it; all of them may not)."""
    import rasterio
    from rasterio.transform import Affine

    folder, _ = tiles
    manifest = load_manifest(IGN)
    source = raster_sources(manifest)[0]
    far = tmp_path / "far.tif"
    with rasterio.open(source.entry.path) as dataset:
        profile, data = dataset.profile, dataset.read()
    profile["transform"] = Affine.translation(1e5, 0) @ profile["transform"]   # 100 km east
    with rasterio.open(far, "w", **profile) as dataset:
        dataset.write(data)
    moved = replace(source, entry=replace(source.entry, path=far))
    with pytest.raises(InputError, match=r"far\.tif: raster does not overlap the cloud"):
        fuse_tiles(folder, tmp_path / "fused", [moved], crs=manifest.crs)
    assert not (tmp_path / "fused").exists()


def test_the_fuse_command_fuses_a_folder_of_tiles_with_a_flights_rasters_and_refuses_a_folder_without_tiles(
        tmp_path, tiles, capsys):
    """``gaussianfusion fuse TILES --flight F -o OUT``: the record as JSON (``--json``), the flight's
    two orthophotos sampled onto every point (as ``sample_raster`` of the whole file gives them,
    nearest here); a folder that holds no tiles is one line naming its missing index, exit 2."""
    import json

    from gaussianfusion_assets.cli import main

    folder, _ = tiles
    assert main(["fuse", str(folder), "--flight", str(IGN), "-o", str(tmp_path / "fused"), "--sampling", "nearest",
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    _, fused, _ = load_tiled_fusion(tmp_path / "fused")
    lidar = read_cloud(IGN_LAZ)
    entry = load_manifest(IGN).inputs["rgb"].rasters[1]   # the IRC orthophoto's near-infrared band
    nir = sample_raster(lidar, read_raster(entry.path), entry.bands, "nearest").values["nir"]
    assert summary["points"] == len(lidar) and summary["sampling"] == "nearest" and len(summary["sources"]) == 2
    known = np.isfinite(nir)
    np.testing.assert_allclose(fused.attrs["nir"][known], nir[known], rtol=0, atol=0.5 / 65535)   # 16-bit LAZ
    assert main(["fuse", str(tmp_path), "--flight", str(IGN), "-o", str(tmp_path / "other")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "tiles.json: no tile index" in error[0] and not (tmp_path / "other").exists()


def test_a_tile_workers_fusion_imports_no_torch():
    """What a tile worker imports to fuse a tile (``tiled_stages``, ``integrate`` and the manifest's
    parameter tables, ``[splats_optimised]`` among them, but not the optimisation itself) leaves
    torch out: about 1.7 s and 240 MB of peak RSS less in every worker process."""
    import subprocess
    import sys

    code = ("import sys, gaussianfusion_core.tiled_stages, gaussianfusion_core.integrate, gaussianfusion_core.flight; "
            "print('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


def test_labelled_tiles_carry_each_tiled_clusterings_labels_and_refuse_a_clustering_of_other_tiles(tmp_path, tiles):
    """``label_tiles``: each tile's LAZ is the fused tile's (laspy's reading, field by field) with
    an int32 field per clustering equal to that clustering's labels of its points, and its COPC
    holds every tile's records; a clustering whose record counts other points is refused in one
    line naming it, with no folder left."""
    import json
    import shutil

    from gaussianfusion_core.cluster import cluster_params
    from gaussianfusion_core.io.las_tiles import load_tiled
    from gaussianfusion_core.tiled_stages import (
        CLUSTER_COLUMN,
        cluster_tiles,
        embed_tiles,
        label_tiles,
        load_tiled_clustering,
    )

    folder, _ = tiles
    manifest = load_manifest(IGN)
    fuse_tiles(folder, tmp_path / "fused", raster_sources(manifest), crs=manifest.crs)
    embed_tiles(folder, tmp_path / "embedding", "raw")
    cluster_tiles(folder, tmp_path / "embedding", tmp_path / "clusters",
                  cluster_params("kmeans", k=5, sample_size=3000, seed=3))
    labels = label_tiles(tmp_path / "fused", {"cluster_raw_kmeans": tmp_path / "clusters"}, tmp_path / "labelled")
    _, expected = load_tiled_clustering(tmp_path / "clusters")
    index = load_tiled(tmp_path / "labelled")
    assert labels.names == ("cluster_raw_kmeans",) and labels.points == len(expected)
    got, numbers = [], []
    for entry in index.tiles:
        las = laspy.read(tmp_path / "labelled" / entry.path)
        fused = laspy.read(tmp_path / "fused" / f"fused_{entry.tile}.laz")
        for name in fused.point_format.dimension_names:
            np.testing.assert_array_equal(las[name], fused[name], err_msg=name)
        assert las["cluster_raw_kmeans"].dtype == np.int32
        got.append(las["cluster_raw_kmeans"])
        numbers.append(np.load(tmp_path / "labelled" / entry.numbers_path))
    order = np.argsort(np.concatenate(numbers))
    np.testing.assert_array_equal(np.concatenate(got)[order], expected[CLUSTER_COLUMN].to_numpy())
    assert (tmp_path / "labelled" / "labelled.vpc").is_file()
    copc = laspy.read(tmp_path / "labelled" / "labelled.copc.laz")   # every tile's records, labels included
    tiles = np.concatenate([laspy.read(tmp_path / "labelled" / entry.path).points.array for entry in index.tiles])
    by_position = ["X", "Y", "Z", "gps_time", "intensity"]
    np.testing.assert_array_equal(np.sort(copc.points.array, order=by_position), np.sort(tiles, order=by_position))

    other = tmp_path / "other-clusters"
    shutil.copytree(tmp_path / "clusters", other)
    record = json.loads((other / "clustering.json").read_text())
    (other / "clustering.json").write_text(json.dumps({**record, "points": record["points"] - 1}))
    with pytest.raises(InputError, match=r"clustering\.json: cluster_other: 60652 points in 16 tiles, the fused cloud "
                                         r"60653 in 16: not the same tiles"):
        label_tiles(tmp_path / "fused", {"cluster_other": other}, tmp_path / "labelled-again")
    assert not (tmp_path / "labelled-again").exists()


def test_a_thermal_orthomosaics_celsius_and_tau_tile_by_tile_equal_the_whole_clouds(tmp_path, tiles):
    """Derived data: real °C draped over the IGN tile (``conftest.draped_thermal_raster``) as a
    centi-kelvin orthomosaic with the manifest's scale. The tiles' temperature, τ (its bounds over
    the whole raster, read once) and modality mask equal the whole cloud's fused product's."""
    from tests.conftest import thermal_raster_flight

    manifest = load_manifest(thermal_raster_flight(tmp_path, "scale = 0.01\noffset = -273.15\n"))
    whole = read_las(write_las(fuse(manifest, {"lidar": read_cloud(IGN_LAZ)}, manifest.params("fused_cloud")),
                               tmp_path / "whole.laz", las14=True))
    sources = raster_sources(manifest)
    assert [source.modality for source in sources] == ["thermal"] and sources[0].tau_bounds is not None
    fusion = fuse_tiles(tiles[0], tmp_path / "fused", sources, crs=manifest.crs)
    _, fused, numbers = load_tiled_fusion(tmp_path / "fused")
    np.testing.assert_array_equal(numbers, np.arange(len(whole)))
    for name in ("temperature", "tau", "source_modality"):
        np.testing.assert_array_equal(fused.attrs[name], whole.attrs[name], err_msg=name)
    assert (whole.attrs["source_modality"] == 0b101).all() and whole.attrs["tau"].std() > 0.1
    assert fusion.known == (len(whole),)


def test_tiled_voxel_downsampling_equals_the_whole_files_and_refuses_a_voxel_wider_than_the_halo(tmp_path, tiles):
    """``downsample_tiles`` against ``prep.voxel_downsample`` of the file read whole, both written
    as LAZ: the same voxels (numbered by their first point), the same attributes, the same
    centroids but where summing in another order moves one across a rounding step of the file's
    scale (1 cm); a 10 m voxel over 8 m halos is refused before any work."""
    from gaussianfusion_core.io.las_tiles import load_tiled, read_tile
    from gaussianfusion_core.prep import voxel_downsample
    from gaussianfusion_core.tiled_stages import DOWNSAMPLE_VPC, downsample_tiles

    folder, _ = tiles
    whole = read_cloud(IGN_LAZ)
    keys = np.floor(whole.xyz / 0.5).astype(np.int64)
    first = np.unique(keys, axis=0, return_index=True)[1]   # each voxel's first point, in np.unique's order
    expected = read_las(write_las(voxel_downsample(whole, 0.5), tmp_path / "whole.laz", las14=True))
    result = downsample_tiles(folder, tmp_path / "voxels", 0.5)
    index = load_tiled(tmp_path / "voxels")
    parts = [read_tile(tmp_path / "voxels", index, entry.tile) for entry in index.tiles]
    numbers = np.concatenate([part.numbers for part in parts])
    got = np.concatenate([part.cloud.xyz for part in parts])[np.argsort(numbers)]
    assert result.points == len(expected) == len(first) and 0.2 * len(whole) < result.points < len(whole)
    np.testing.assert_array_equal(np.sort(numbers), np.sort(first))
    by_first = np.argsort(first)
    np.testing.assert_allclose(got, expected.xyz[by_first], rtol=0, atol=0.0100001)
    assert (np.abs(got - expected.xyz[by_first]) > 1e-9).mean() < 0.001
    for name in ("classification", "intensity", "red"):
        values = np.concatenate([part.cloud.attrs[name] for part in parts])[np.argsort(numbers)]
        np.testing.assert_array_equal(values, expected.attrs[name][by_first], err_msg=name)
    assert (tmp_path / "voxels" / DOWNSAMPLE_VPC).is_file()
    with pytest.raises(InputError, match=r"tiles\.json: the tiles' halo \(8\) is narrower than the voxel \(10\)"):
        downsample_tiles(folder, tmp_path / "wide", 10.0)
    assert not (tmp_path / "wide").exists()


def test_the_downsample_command_writes_voxels_per_tile_and_refuses_a_voxel_that_is_not_positive(tmp_path, tiles, capsys):
    import json

    from gaussianfusion_assets.cli import main
    from gaussianfusion_core.prep import voxel_downsample

    folder, _ = tiles
    assert main(["downsample", str(folder), "--voxel", "1.5", "-o", str(tmp_path / "voxels"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["voxel"] == 1.5 and summary["points"] == len(voxel_downsample(read_cloud(IGN_LAZ), 1.5))
    assert main(["downsample", str(folder), "--voxel", "0", "-o", str(tmp_path / "none")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "the voxel size must be positive, got 0.0" in error[0]
    assert not (tmp_path / "none").exists()
