"""The pages a user opens, in a real browser (Debian's chromium under selenium): the flight
report from file://, the Dagster UI and the MLflow UI, each server started here on a free
127.0.0.1 port and stopped after. Screenshots go to test-artifacts/."""

import io
import sys
import time
from pathlib import Path

import dagster as dg
import numpy as np
import pytest
from PIL import Image
from selenium.common.exceptions import WebDriverException

from gaussianfusion_assets.engine import ASSET_GROUPS
from gaussianfusion_assets.settings import store_environment
from tests.browser import chromium, console_errors, free_port, needs_chromium, screenshot, server, wait_for
from tests.test_report import SECTIONS

pytestmark = [pytest.mark.slow, needs_chromium]
BIN = f"{Path(sys.executable).parent}/"  # the servers of this environment


def _picture(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def _distinct_colours(picture: np.ndarray) -> int:
    return len(np.unique(picture.reshape(-1, 3), axis=0))


def _drawn(element, unlike: np.ndarray | None = None) -> np.ndarray | None:
    """The element's pixels once it shows a drawing (more than 200 colours; a blank WebGL canvas
    has a handful) and, with ``unlike``, once at least 100 of its pixels changed colour; else None."""
    picture = _picture(element.screenshot_as_png)
    if _distinct_colours(picture) <= 200:
        return None
    if unlike is not None and (picture.shape != unlike.shape
                               or (np.abs(picture.astype(int) - unlike).sum(axis=2) > 30).sum() < 100):
        return None
    return picture


def _environment(settings) -> dict:
    env = store_environment(settings.dagster_home.parent, settings.products_root)
    env.update(DAGSTER_HOME=str(settings.dagster_home), GAUSSIANFUSION_FLIGHTS=str(settings.flights_root),
               MLFLOW_TRACKING_URI=settings.mlflow_tracking_uri, GAUSSIANFUSION_MLFLOW_ARTIFACTS=str(settings.mlflow_artifacts),
               DAGSTER_DISABLE_TELEMETRY="1", MLFLOW_DISABLE_TELEMETRY="true")
    return env


def test_the_report_page_opens_from_file_with_every_section_every_image_and_a_3d_view_that_draws(lund_flight):
    settings, _ = lund_flight
    page = settings.products_root / "lund" / "report" / "report.html"
    with chromium() as driver:
        started = time.perf_counter()
        driver.get(page.as_uri())
        view = wait_for(lambda: driver.find_elements("css selector", "#view3d canvas") and
                        driver.find_element("css selector", "#view3d"), 120, what="the 3D view's canvas")
        opened = time.perf_counter() - started
        assert driver.execute_script("return Array.from(document.querySelectorAll('section')).map(s => s.id)") == SECTIONS
        images = driver.execute_script(
            "return Array.from(document.images).map(i => [i.alt, i.complete && i.naturalWidth > 0])")
        assert images and all(loaded for _, loaded in images), [alt for alt, loaded in images if not loaded]
        driver.execute_script("arguments[0].scrollIntoView({block: 'center'})", view)  # below the sticky nav
        first = wait_for(lambda: _drawn(view), 60, 1.0, "points drawn in the 3D view")
        buttons = driver.find_elements("css selector", "#view3d .updatemenu-button")
        labels = [button.text for button in buttons]
        assert labels[0] == "RGB" and any(label.startswith("cluster") for label in labels), labels
        buttons[[i for i, label in enumerate(labels) if label.startswith("cluster")][0]].click()
        wait_for(lambda: _drawn(view, unlike=first), 30, 1.0, "the cluster colouring")
        screenshot(driver, "report_lund_3d_view")
        driver.execute_script("window.scrollTo(0, 0)")
        screenshot(driver, "report_lund")
        assert console_errors(driver) == []
    print(f"report page drawn in {opened:.1f} s")


def _group_assets() -> dict[str, list[str]]:
    groups: dict[str, list[str]] = {}
    for key, group in ASSET_GROUPS.items():
        groups.setdefault(group, []).append(key.to_user_string())
    return groups


@pytest.fixture(scope="module")
def dagster_ui(lund_flight):
    settings, _ = lund_flight
    port = free_port()
    # dagster dev: the webserver and the daemon, which launches the runs the UI queues
    with server([f"{BIN}dagster", "dev", "-w", "workspace.yaml", "-h", "127.0.0.1", "-p", str(port)], port,
                _environment(settings), "/server_info") as url:
        yield url


def test_the_dagster_ui_lists_every_group_and_every_asset(dagster_ui):
    with chromium(1400, 6000) as driver:  # tall: the asset lists render only the rows in view
        for group, assets in _group_assets().items():
            driver.get(f"{dagster_ui}/locations/gaussianfusion/asset-groups/{group}/list")
            text = wait_for(lambda: (body := driver.find_element("tag name", "body").text)
                            and all(name in body.split() for name in assets) and body, 90, 1.0,
                            f"the {group} group's {len(assets)} assets")
            assert group in text
        driver.get(f"{dagster_ui}/asset-groups")
        wait_for(lambda: all(group in driver.find_element("tag name", "body").text.split()
                             for group in _group_assets()), 60, 1.0, "every group in the lineage view")
        screenshot(driver, "dagster_asset_groups")


def test_the_dagster_ui_shows_a_flights_materialized_assets_with_their_metadata_and_figure(dagster_ui):
    with chromium(1400, 1600) as driver:
        driver.get(f"{dagster_ui}/assets/sensor_clouds?partition=lund")
        text = wait_for(lambda: (body := driver.find_element("tag name", "body").text)
                        and "rgb_points" in body and body, 90, 1.0, "sensor_clouds' metadata")
        assert "Latest materialization" in text and "lund" in text
        for key in ("seconds", "peak_ram_mb", "rgb_points", "rgb_registered_images"):
            assert key in text.split(), key
        driver.get(f"{dagster_ui}/assets/clusters_geometric_kmeans?partition=lund")
        wait_for(lambda: "plan_view" in driver.find_element("tag name", "body").text, 90, 1.0, "the plan view entry")
        row = driver.find_element("xpath", "//tr[.//*[text()='plan_view']]")
        row.find_element("xpath", ".//*[contains(text(), 'Show Markdown')]").click()
        wait_for(lambda: driver.execute_script(
            "return Array.from(document.images).some(i => i.src.startsWith('data:image/jpeg') && i.naturalWidth > 100)"),
            30, 0.5, "the plan view image")
        screenshot(driver, "dagster_plan_view")


def test_a_materialization_launched_from_the_dagster_ui_materialize_button_succeeds(dagster_ui, lund_flight):
    _, instance = lund_flight
    before = {run.run_id for run in instance.get_runs()}
    with chromium(1400, 1200) as driver:
        driver.get(f"{dagster_ui}/assets/integration_metrics?partition=lund")
        def launch_dialog():
            """The launch dialog once open; until then, click Materialize (again: a click before
            the page has loaded the asset's definition does nothing)."""
            dialogs = driver.find_elements("css selector", "[role='dialog'], .bp5-dialog")
            if dialogs:
                return dialogs[0]
            buttons = driver.find_elements("xpath", "//button[contains(., 'Materialize')]")
            if buttons:
                try:
                    buttons[0].click()
                except WebDriverException:
                    pass
            return None

        dialog = wait_for(launch_dialog, 120, 3.0, "the launch dialog")
        screenshot(driver, "dagster_launch_dialog")
        partition_box = dialog.find_elements("css selector", "input[placeholder*='artition'], textarea")
        if partition_box:
            partition_box[0].clear()
            partition_box[0].send_keys("lund")
        wait_for(lambda: dialog.find_elements("xpath", ".//button[contains(., 'Launch')]"), 30, 0.5, "Launch")
        dialog.find_element("xpath", ".//button[contains(., 'Launch')]").click()
        run = wait_for(lambda: [run for run in instance.get_runs() if run.run_id not in before], 60, 1.0,
                       "a run launched from the UI")[0]
        finished = wait_for(lambda: (state := instance.get_run_by_id(run.run_id)).is_finished and state, 300, 2.0,
                            "the launched run to end")
        screenshot(driver, "dagster_launched_run")
    assert finished.status == dg.DagsterRunStatus.SUCCESS, finished.status
    assert finished.tags.get("dagster/partition") == "lund"
    records = instance.fetch_materializations(dg.AssetRecordsFilter(
        asset_key=dg.AssetKey("integration_metrics"), asset_partitions=["lund"]), limit=1).records
    assert records[0].run_id == run.run_id


def test_the_mlflow_ui_lists_the_flights_runs_and_compares_two_side_by_side(lund_flight):
    from mlflow.tracking import MlflowClient

    settings, _ = lund_flight
    client = MlflowClient(tracking_uri=settings.mlflow_tracking_uri)
    experiment = client.get_experiment_by_name("gaussianfusion/lund")
    runs = {run.info.run_name: run for run in client.search_runs([experiment.experiment_id], max_results=500)}
    compared = [runs["clusters_geometric_kmeans"], runs["clusters_geometric_hdbscan"]]
    port = free_port()
    command = [f"{BIN}mlflow", "server", "--backend-store-uri", settings.mlflow_tracking_uri,
               "--default-artifact-root", str(settings.mlflow_artifacts), "--host", "127.0.0.1", "--port", str(port),
               "--workers", "1"]
    with server(command, port, _environment(settings), "/health") as url, chromium(1600, 2400) as driver:
        driver.get(f"{url}/#/experiments/{experiment.experiment_id}/runs")
        wait_for(lambda: all(name in driver.find_element("tag name", "body").text
                             for name in ("clusters_geometric_kmeans", "clusters_raw_dbscan", "sensor_clouds")),
                 120, 1.0, "the flight's runs in the experiment")
        screenshot(driver, "mlflow_experiment")
        ids = ",".join(f'"{run.info.run_id}"' for run in compared)
        driver.get(f'{url}/#/compare-runs?runs=[{ids}]&experiments=["{experiment.experiment_id}"]')
        text = wait_for(lambda: (body := driver.find_element("tag name", "body").text)
                        and "silhouette" in body and body, 120, 1.0, "the compared metrics")
        for run in compared:
            assert run.info.run_name in text
            value = run.data.metrics["clusters"]
            assert f"{value:g}" in text
        screenshot(driver, "mlflow_compare")
