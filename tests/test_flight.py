"""The flight manifest: parsing, validation with clear messages, and fingerprints."""

import shutil

import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.flight import (
    STAGE_PARAMS,
    discover_flights,
    inputs_fingerprint,
    load_manifest,
    stage_fingerprint,
)
from tests.conftest import FLIGHTS, IGN_FLIGHT


def test_sample_flights_are_discovered_and_parsed():
    assert discover_flights(FLIGHTS) == ["autzen", "autzen-bmx", "ign-77055-627760", "lund", "thermal-m2ea"]
    manifest = load_manifest(IGN_FLIGHT)
    assert manifest.flight_id == "ign-77055-627760"
    assert manifest.inputs["lidar"].cloud.is_file()
    assert [r.bands for r in manifest.inputs["rgb"].rasters] == [("red", "green", "blue"), ("nir", "", "")]
    assert manifest.params("fused_cloud").sampling == "bilinear"


def _manifest_with(tmp_path, text: str):
    folder = tmp_path / "flight"
    shutil.copytree(IGN_FLIGHT, folder)
    (folder / "flight.toml").write_text(text)
    return folder


def test_unknown_modality_is_rejected_naming_the_manifest(tmp_path):
    folder = _manifest_with(tmp_path, '[inputs.radar]\ncloud = "x.laz"\n')
    with pytest.raises(InputError, match=r"flight.toml: unknown modality in \[inputs\] 'radar'"):
        load_manifest(folder)


def test_misspelt_key_is_rejected_with_a_suggestion(tmp_path):
    folder = _manifest_with(tmp_path, '[inputs.lidar]\ncloud = "a.laz"\n[fused_cloud]\nsampling_method = "nearest"\n')
    with pytest.raises(InputError, match="did you mean 'sampling'"):
        load_manifest(folder)
    folder = _manifest_with(tmp_path / "b", '[inputs.lidar]\ncloud = "a.laz"\n[fused_clod]\n')
    with pytest.raises(InputError, match="did you mean 'fused_cloud'"):
        load_manifest(folder)


def test_stage_fingerprint_changes_only_for_the_stage_whose_parameter_changed(tmp_path):
    original = load_manifest(IGN_FLIGHT)
    text = (IGN_FLIGHT / "flight.toml").read_text().replace('sampling = "bilinear"', 'sampling = "nearest"')
    changed = load_manifest(_manifest_with(tmp_path, text))
    assert stage_fingerprint(changed, "fused_cloud") != stage_fingerprint(original, "fused_cloud")
    assert stage_fingerprint(changed, "sensor_clouds") == stage_fingerprint(original, "sensor_clouds")
    assert inputs_fingerprint(changed) == inputs_fingerprint(original)


def test_inputs_fingerprint_follows_the_input_files_bytes(tmp_path):
    folder = _manifest_with(tmp_path, (IGN_FLIGHT / "flight.toml").read_text())
    before = inputs_fingerprint(load_manifest(folder))
    raster = folder / "test_data_irc.tif"
    raster.write_bytes(raster.read_bytes() + b"\0")
    assert inputs_fingerprint(load_manifest(folder)) != before


@pytest.mark.parametrize("text, message", [
    ('[inputs.thermal]\nscale = 0.01\n', r"\[inputs.thermal\] has 'scale' without 'raster' or 'images'"),
    ('[inputs.thermal]\nimages = "frames"\nbands = ["temperature"]\n', "has 'bands' without 'raster'"),
    ('[inputs.thermal]\nimages = "frames"\nscale = true\n', "scale and offset of the images of"),
    ('[inputs.thermal]\nraster = "t.tif"\nscale = "0.01"\n', "scale and offset of 't.tif' must be numbers"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds]\ntau = "zscore"\n', "unknown τ normalisation 'zscore'"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds]\ntau_percentiles = [99, 1]\n', "0 ≤ low < high ≤ 100"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds]\ntau_percentiles = [1]\n', "must be two numbers"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds]\naltitude = "baro"\n', "altitude must be one of absolute, relative"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds]\nsift_first_octave = 1\n', "sift_first_octave must be -1 or 0, got 1"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds]\nspatial_neighbours = 0\n',
     "spatial_neighbours must be a whole number of images ≥ 1, got 0"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds.thermal]\nemisivity = 0.9\n',
     r"unknown parameter in \[sensor_clouds.thermal\] 'emisivity' \(did you mean 'emissivity'\?\)"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds.thermal]\nemissivity = 1.5\n',
     r"\[sensor_clouds.thermal\] emissivity must be a number in 0.0 – 1.0"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds.thermal]\ndistance = "far"\n', "distance must be a number"),
    ('[inputs.lidar]\ncloud = "a.laz"\n[sensor_clouds.thermal]\nbackend = "flirpy"\n', "unknown thermal backend 'flirpy'"),
])
def test_bad_thermal_scale_or_tau_parameters_are_rejected(tmp_path, text, message):
    with pytest.raises(InputError, match=message):
        load_manifest(_manifest_with(tmp_path, text))


def test_raster_scale_is_part_of_the_inputs_fingerprint(tmp_path):
    base = '[inputs.lidar]\ncloud = "test_data_77055_627760_LA93_IGN69.laz"\n[inputs.thermal]\nraster = "test_data_rgb.tif"\n'
    first = inputs_fingerprint(load_manifest(_manifest_with(tmp_path / "a", base + "scale = 0.01\n")))
    second = inputs_fingerprint(load_manifest(_manifest_with(tmp_path / "b", base + "scale = 0.02\n")))
    assert first != second


def test_clusters_table_sets_shared_settings_and_each_clusterer_its_own_but_not_method_or_seed(tmp_path):
    base = '[inputs.lidar]\ncloud = "test_data_77055_627760_LA93_IGN69.laz"\n[clusters]\n'
    manifest = load_manifest(_manifest_with(tmp_path / "a", base + "seeds = [1, 2]\nreduce_dims = 8\n"
                                                                   "[clusters.kmeans]\nk = 5\n"
                                                                   "[clusters.hdbscan]\nmin_cluster_size = 50\n"))
    run = manifest.params("clusters").for_run("hdbscan", 2)
    assert (run.method, run.seed, run.reduce_dims, run.settings.min_cluster_size) == ("hdbscan", 2, 8, 50)
    assert manifest.params("clusters").for_run("kmeans", 1).settings.k == 5
    assert manifest.params("clusters").for_run("dbscan", 1).settings.eps == 0.0  # defaults filled in
    settings = manifest.settings("clusters")
    assert "method" not in settings and settings["seeds"] == (1, 2) and settings["clusterers"]["kmeans"]["k"] == 5
    plain = load_manifest(_manifest_with(tmp_path / "p", base))
    assert stage_fingerprint(plain, "clusters") != stage_fingerprint(manifest, "clusters")
    with pytest.raises(InputError, match=r"unknown parameter in \[clusters\] 'method'"):
        load_manifest(_manifest_with(tmp_path / "b", base + 'method = "kmeans"\n'))
    with pytest.raises(InputError, match="seeds must name at least one seed"):
        load_manifest(_manifest_with(tmp_path / "c", base + "seeds = []\n"))
    with pytest.raises(InputError, match=r"'k' is a parameter of kmeans: set it in \[clusters.kmeans\]"):
        load_manifest(_manifest_with(tmp_path / "d", base + "k = 5\n"))
    with pytest.raises(InputError, match=r"\[clusters.dbscan\] unknown parameter 'k' of clusterer 'dbscan'"):
        load_manifest(_manifest_with(tmp_path / "e", base + "[clusters.dbscan]\nk = 5\n"))
    with pytest.raises(InputError, match=r"\[clusters.kmeans\] k_range must be \(low, high\) with low ≤ high"):
        load_manifest(_manifest_with(tmp_path / "f", base + "[clusters.kmeans]\nk_range = [9, 3]\n"))
    with pytest.raises(InputError, match=r"\[clusters\] reduce_dims must be a int in \[0"):
        load_manifest(_manifest_with(tmp_path / "g", base + "reduce_dims = -1\n"))


def test_thermal_measurement_parameters_are_part_of_the_sensor_clouds_fingerprint_only(tmp_path):
    base = '[inputs.lidar]\ncloud = "test_data_77055_627760_LA93_IGN69.laz"\n'
    plain = load_manifest(_manifest_with(tmp_path / "a", base))
    tuned = load_manifest(_manifest_with(tmp_path / "b", base + '[sensor_clouds.thermal]\nemissivity = 0.95\n'
                                                            'distance = "rangefinder"\nhumidity = 40\n'))
    thermal = tuned.params("sensor_clouds").thermal
    assert (thermal.emissivity, thermal.distance, thermal.humidity) == (0.95, "rangefinder", 40.0)
    assert plain.params("sensor_clouds").thermal.emissivity is None  # each frame keeps its embedded value
    assert stage_fingerprint(plain, "sensor_clouds") != stage_fingerprint(tuned, "sensor_clouds")
    assert all(stage_fingerprint(plain, stage) == stage_fingerprint(tuned, stage)
               for stage in STAGE_PARAMS if stage != "sensor_clouds")
    assert inputs_fingerprint(plain) == inputs_fingerprint(tuned)


@pytest.mark.parametrize("where", ["parent", "absolute", "symlink"])
def test_an_input_outside_the_flight_folder_is_refused_naming_the_manifest(tmp_path, where):
    folder = _manifest_with(tmp_path, "")
    outside = tmp_path / "elsewhere.laz"
    shutil.copy(folder / "test_data_77055_627760_LA93_IGN69.laz", outside)
    if where == "symlink":
        (folder / "linked.laz").symlink_to(outside)
    name = {"parent": "../elsewhere.laz", "absolute": str(outside), "symlink": "linked.laz"}[where]
    (folder / "flight.toml").write_text(f'[inputs.lidar]\ncloud = "{name}"\n')
    with pytest.raises(InputError, match=r"flight.toml: \[inputs.lidar\] cloud .* leads outside the flight folder"):
        load_manifest(folder)
