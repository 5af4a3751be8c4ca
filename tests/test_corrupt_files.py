"""The corrupt real files of fixtures/corrupt (see its PROVENANCE.md): each command refuses its
file with exit status 2 and one line that names the file and the problem, and writes nothing."""

import pytest

from gaussianfusion_assets.cli import main
from tests.conftest import FIXTURES

CORRUPT = FIXTURES / "corrupt"


@pytest.mark.parametrize("args, problem", [
    (["info", "truncated.laz"], "truncated or corrupt compressed points"),
    (["info", "wrong_point_count.las"], "truncated: the header declares 1500 points"),
    (["info", "more_vertices_than_body.ply"], "truncated: expected 800 vertices"),
    (["thermal", "cut_app3.jpg"], "corrupt JPEG: a segment runs past the end of the file"),
], ids=lambda value: value[1] if isinstance(value, list) else None)
def test_a_corrupt_file_exits_2_with_one_line_naming_it(args, problem, tmp_path, capsys):
    command, name = args
    out = tmp_path / "out"
    extra = ["-o", str(out)] if command == "thermal" else []
    assert main([command, str(CORRUPT / name), *extra]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and f"{CORRUPT / name}: {problem}" in error, error
    assert not out.exists()


@pytest.mark.parametrize("flight, problem", [
    ("path-outside", "cloud '../../../flights/autzen/autzen_trim.las' leads outside the flight folder"),
    ("symlink-outside", "cloud 'autzen.las' leads outside the flight folder through a symlink"),
])
def test_a_manifest_naming_a_file_outside_its_folder_exits_2_with_one_line(flight, problem, tmp_path,
                                                                            monkeypatch, capsys):
    for name, value in (("GAUSSIANFUSION_PRODUCTS", tmp_path / "products"), ("DAGSTER_HOME", tmp_path / "dagster"),
                        ("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}"),
                        ("GAUSSIANFUSION_MLFLOW_ARTIFACTS", tmp_path / "artifacts")):
        monkeypatch.setenv(name, str(value))
    assert main(["materialize", "--flights-root", str(CORRUPT / "flights"), "--flight", flight]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and f"{CORRUPT / 'flights' / flight / 'flight.toml'}: [inputs.lidar] {problem}" in error
    assert not any((tmp_path / "products").rglob("*.laz"))
