"""The flight report: its HTML pieces against plain definitions, and the page of real flights
(made by the ``report`` asset and by ``gaussianfusion report``) with every section and nothing
fetched from a network."""

import os
import re
from html.parser import HTMLParser

import dagster as dg
import numpy as np
import pandas as pd
import pytest

from gaussianfusion_assets.cli import main
from gaussianfusion_core.report import UNKNOWN_GREY, _hex, scalar_colours, table_html

SECTIONS = ["inputs", "registration", "integration", "change", "clustering", "projections", "renders", "tiles",
            "costs", "view", "products"]


def test_a_table_shows_an_undefined_value_as_a_dash_never_as_zero():
    page = table_html(pd.DataFrame({"metric": ["ARI", "silhouette"], "value": [0.0, float("nan")]}), "scores")
    cells = re.findall(r"<td>(.*?)</td>", page)
    assert cells == ["ARI", "0", "silhouette", "—"]


def test_view_colours_are_the_hex_of_each_value_and_grey_where_unknown():
    rgb = np.array([[1.0, 0.0, 0.5], [0.2, 0.4, 0.6], [np.nan, 0.1, 0.1]])
    expected = ["#{:02x}{:02x}{:02x}".format(*(int(round(v * 255)) for v in row)) for row in rgb[:2]]
    assert _hex(rgb) == [*expected, UNKNOWN_GREY]
    colours, _ = scalar_colours(np.array([1.0, np.nan, 3.0, 2.0]))
    assert np.isnan(colours[1]).all() and np.isfinite(colours[[0, 2, 3]]).all()


class _Page(HTMLParser):
    """Every section id, image source, script source and link of a page, read plainly."""

    def __init__(self):
        super().__init__()
        self.sections, self.images, self.scripts, self.links, self.stylesheets = [], [], [], [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "section":
            self.sections.append(attrs.get("id"))
        elif tag == "img":
            self.images.append(attrs.get("src", ""))
        elif tag == "script" and attrs.get("src"):
            self.scripts.append(attrs["src"])
        elif tag == "a":
            self.links.append(attrs.get("href", ""))
        elif tag == "link":
            self.stylesheets.append(attrs.get("href", ""))


def parsed(path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


@pytest.mark.slow  # a whole flight: SfM, 27 clusterings, splats fitted to photos (about 3 minutes, once a session)
def test_the_report_asset_writes_one_self_contained_page_with_every_section(lund_flight):
    settings, instance = lund_flight
    path = settings.products_root / "lund" / "report" / "report.html"
    page = parsed(path)
    assert page.sections == SECTIONS
    assert page.scripts == []  # plotly is inlined: nothing to fetch
    assert page.images and all(src.startswith("data:image/png;base64,") for src in page.images)
    text = path.read_text(encoding="utf-8")
    assert page.stylesheets == []
    assert all(not link.startswith(("http:", "https:")) or link.startswith("http://127.0.0.1") for link in page.links)
    # the renders section holds the held-out table, one row per held-out frame of render_metrics
    frames = pd.read_parquet(settings.products_root / "lund" / "render_metrics" / "render_metrics.parquet")["frame"]
    assert all(f"<td>{frame}</td>" in text for frame in frames)
    # every product file is linked, relative to the page
    files = {p.relative_to(settings.products_root / "lund").as_posix()
             for p in (settings.products_root / "lund").rglob("*") if p.is_file() and p.parent.name != "report"}
    assert files <= {link.removeprefix("../") for link in page.links}
    assert path.stat().st_size < 30e6
    record = instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=dg.AssetKey("report"),
                                                                   asset_partitions=["lund"]), limit=1).records[0]
    assert record.asset_materialization.metadata["sections"].value.count(",") == len(SECTIONS) - 1


@pytest.mark.slow  # shares the flight of the test above
def test_the_report_command_writes_a_page_per_flight_and_an_index_linking_them(lund_flight, tmp_path, monkeypatch,
                                                                               capsys):
    settings, instance = lund_flight
    monkeypatch.setenv("GAUSSIANFUSION_PRODUCTS", str(settings.products_root))
    monkeypatch.setenv("GAUSSIANFUSION_FLIGHTS", str(settings.flights_root))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", settings.mlflow_tracking_uri)
    monkeypatch.setattr("gaussianfusion_assets.cli._dagster_instance", lambda home: instance)
    assert main(["report", "-o", str(tmp_path / "site")]) == 0
    index = parsed(tmp_path / "site" / "index.html")
    assert index.links == ["lund.html"]
    page = parsed(tmp_path / "site" / "lund.html")
    assert page.sections == SECTIONS
    product_links = [link for link in page.links if link.startswith("file://")]
    assert product_links and all((settings.products_root / "lund").as_uri() in link for link in product_links)
    # the costs table has a row per asset the flight materialized (not those it does not make), with its seconds
    text = (tmp_path / "site" / "lund.html").read_text(encoding="utf-8")
    costs = text[text.index("id='costs'"):text.index("id='view'")]
    made = [key for key in instance.get_asset_keys() if (event := instance.get_latest_materialization_event(key))
            and event.asset_materialization.tags.get("dagster/data_version") != "not-made" and key.path[-1] != "report"]
    assert costs.count("<tr>") - 1 == len(made) == 67 - 42 - 1   # 42 assets of seven encoders not made
    assert "lund.html" in capsys.readouterr().out
    # run again: the page is newer than every product, so it is kept; a changed product rebuilds it
    written = (tmp_path / "site" / "lund.html").stat().st_mtime_ns
    assert main(["report", "-o", str(tmp_path / "site")]) == 0
    assert "lund.html: up to date" in capsys.readouterr().out
    assert (tmp_path / "site" / "lund.html").stat().st_mtime_ns == written
    assert parsed(tmp_path / "site" / "index.html").links == ["lund.html"]
    product = settings.products_root / "lund" / "integration_metrics" / "integration_metrics.parquet"
    os.utime(product, ns=(written + 10**9, written + 10**9))
    assert main(["report", "-o", str(tmp_path / "site")]) == 0
    assert f"lund.html: {len(SECTIONS)} sections" in capsys.readouterr().out


def test_the_report_command_names_a_flight_without_products_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("GAUSSIANFUSION_PRODUCTS", str(tmp_path / "products"))
    (tmp_path / "products" / "autzen").mkdir(parents=True)
    assert main(["report", "nowhere", "-o", str(tmp_path / "site")]) == 2
    error = capsys.readouterr().err.strip()
    assert error.count("\n") == 0 and "nowhere" in error and "autzen" in error
    assert not (tmp_path / "site").exists()


def test_the_report_of_a_registered_flight_shows_the_verdict_residual_figures_and_a_residual_colouring(
        tmp_path, flights_root, monkeypatch):
    """The RGB cloud is half of the real IGN tile moved by a known motion (derived data). Then
    ``materialize --report DIR``'s index links that page where the asset wrote it, building none."""
    from gaussianfusion_assets.engine import materialize_flights
    from gaussianfusion_assets.settings import Settings
    from gaussianfusion_core.io import read_cloud
    from tests.test_assets import IGN, _two_cloud_flight
    from tests.test_register import random_motion

    settings = Settings(flights_root, tmp_path / "products", tmp_path / "dagster", f"sqlite:///{tmp_path / 'mlflow.db'}",
                        tmp_path / "artifacts")
    motion = random_motion(read_cloud(flights_root / IGN / "test_data_77055_627760_LA93_IGN69.laz"),
                           np.random.default_rng(12))
    flight, _ = _two_cloud_flight(settings, None, motion)
    with dg.DagsterInstance.ephemeral() as instance:
        outcomes = materialize_flights(instance, settings, [flight], ("integration", "change", "report"))
    assert {outcome.status for outcome in outcomes} == {"materialized"}
    text = (settings.products_root / flight / "report" / "report.html").read_text(encoding="utf-8")
    registration = text[text.index("id='registration'"):text.index("id='integration'")]
    assert "<td>converged</td>" in registration
    assert "alt='rgb: residual histogram'" in registration and "alt='rgb: residual map (seen from above)'" in registration
    assert '"label": "residual (' in text or '"label":"residual (' in text
    clustering = text[text.index("id='clustering'"):text.index("id='projections'")]
    assert "clustering_metrics was not made" in clustering  # the clustering group was not run: said, not hidden

    import argparse

    from gaussianfusion_assets.cli import _report

    for variable, value in (("GAUSSIANFUSION_PRODUCTS", settings.products_root), ("GAUSSIANFUSION_FLIGHTS", flights_root),
                            ("DAGSTER_HOME", tmp_path / "dagster")):
        monkeypatch.setenv(variable, str(value))
    site = tmp_path / "site"
    assert _report(argparse.Namespace(flights=[flight], output_dir=site, force=False, asset_pages=True)) == 0
    assert f"href='../products/{flight}/report/report.html'" in (site / "index.html").read_text(encoding="utf-8")
    assert not (site / f"{flight}.html").exists()
