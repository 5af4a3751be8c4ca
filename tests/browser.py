"""What the browser tests share: Debian's chromium driven by selenium (headless, software WebGL),
servers started on a free 127.0.0.1 port and stopped after, and screenshots kept as artifacts."""

import contextlib
import os
import shutil
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")
#: Screenshots of the pages the browser tests open (``make test`` keeps them after the run).
ARTIFACTS = Path(os.environ.get("GAUSSIANFUSION_TEST_ARTIFACTS", Path(__file__).resolve().parent.parent / "test-artifacts"))

needs_chromium = pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                                    reason="Debian's chromium and chromium-driver are not installed (make system-tools)")


@contextlib.contextmanager
def chromium(width: int = 1400, height: int = 1000):
    """A headless chromium (WebGL through SwiftShader, browser console kept) under selenium."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={width},{height}",
                     "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-extensions"):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(180)
    try:
        yield driver
    finally:
        driver.quit()


def console_errors(driver) -> list[str]:
    """The page's console lines at level SEVERE (errors)."""
    return [entry["message"] for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]


def screenshot(driver, name: str) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    driver.save_screenshot(str(path))
    return path


def wait_for(condition, seconds: float = 120, every: float = 0.5, what: str = "condition"):
    """Poll ``condition()`` until it returns something other than None, False or an empty list or
    string; that value, or a failed test."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        value = condition()
        if value is not None and value is not False and not (isinstance(value, (list, str)) and not value):
            return value
        time.sleep(every)
    pytest.fail(f"waited {seconds:.0f} s for {what}")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextlib.contextmanager
def server(command: list[str], port: int, env: dict, ready_path: str = "/", seconds: float = 240):
    """Run ``command`` (a server on 127.0.0.1:``port``) until the block ends; waits for
    ``ready_path`` to answer first. Its output goes to a log beside the screenshots."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    log = (ARTIFACTS / f"{Path(command[0]).name}-{port}.log").open("wb")
    process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def answers():
        if process.poll() is not None:
            pytest.fail(f"{command[0]} exited with {process.returncode} (see {log.name})")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}{ready_path}", timeout=5) as response:
                return response.status == 200
        except OSError:
            return False

    try:
        wait_for(answers, seconds, 1.0, f"{command[0]} on port {port}")
        yield f"http://127.0.0.1:{port}"
    finally:
        os.killpg(process.pid, 15)
        try:
            process.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, 9)
            process.wait()
        log.close()
