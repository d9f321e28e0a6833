"""JupyterLab in a real browser: notebook 07 opened as a student opens it, run in JupyterLab by
headless Chromium (Debian's ``chromium`` and ``chromium-driver``, driven by selenium), its
ipywidgets frame browser rendered and stepped with its next/previous buttons. Screenshots are kept
in ``$MMN_TEST_ARTIFACTS/browser`` (default ``test-artifacts/browser`` in the repository) for CI to
keep. Without a browser the test is skipped; under CI a skip fails the run (the root conftest.py),
and ``.ci/run`` installs the browser."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = "07_failure_analysis.ipynb"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


def _need_browser():
    missing = [n for n, p in (("chromium", CHROMIUM), ("chromedriver", CHROMEDRIVER)) if p is None]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip)")
    if missing:
        message = f"no browser for the JupyterLab test: {', '.join(missing)} missing " \
                  "(apt-get install chromium chromium-driver; pip install -r environment.txt)"
        pytest.skip(message)                  # under CI a skip fails the run (conftest.py)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def jupyterlab(tiny_world_dataset, tmp_path_factory):
    """A JupyterLab server on the tiny preset, serving a copy of the notebooks folder."""
    _need_browser()
    root = tmp_path_factory.mktemp("lab")
    shutil.copy(REPO / "notebooks" / NOTEBOOK, root / NOTEBOOK)
    port, token = _free_port(), "mmn-browser-test"
    env = dict(os.environ, MMN_PRESET="tiny", MMN_PROGRESS="0", JUPYTER_CONFIG_DIR=str(root / ".jupyter"))
    log = open(root / "jupyterlab.log", "w")
    server = subprocess.Popen(
        [sys.executable, "-m", "jupyter", "lab", "--no-browser", f"--port={port}", "--ip=127.0.0.1",
         f"--ServerApp.token={token}", f"--ServerApp.root_dir={root}", "--allow-root",
         "--LabApp.expose_app_in_browser=True", "--ServerApp.disable_check_xsrf=True",
         "--LabServerApp.open_browser=False"],
        cwd=root, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 120
    while True:
        try:
            urllib.request.urlopen(f"{url}/api/status?token={token}", timeout=2).read()
            break
        except OSError:
            if server.poll() is not None or time.time() > deadline:
                log.close()
                raise RuntimeError(f"JupyterLab did not start:\n{(root / 'jupyterlab.log').read_text()[-3000:]}")
            time.sleep(1)
    yield {"url": url, "token": token, "root": root}
    server.terminate()
    try:
        server.wait(timeout=20)
    except subprocess.TimeoutExpired:
        server.kill()
    log.close()


@pytest.fixture(scope="module")
def chromium():
    _need_browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1400,1800"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    yield driver
    driver.quit()


def _artifacts() -> Path:
    out = Path(os.environ.get("MMN_TEST_ARTIFACTS", REPO / "test-artifacts")) / "browser"
    out.mkdir(parents=True, exist_ok=True)
    return out


def _wait(driver, condition, timeout: float, what: str):
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        return WebDriverWait(driver, timeout, poll_frequency=0.5).until(condition)
    except TimeoutException:
        driver.save_screenshot(str(_artifacts() / "timeout.png"))
        raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} "
                             f"(screenshot: {_artifacts() / 'timeout.png'})") from None


def _browser_text(driver) -> str:
    """The printed record at the top of the frame browser's output area ('' until drawn)."""
    return driver.execute_script("""
        const box = document.querySelector('.mmn-failure-browser');
        if (!box) return '';
        const pre = box.querySelector('.jp-OutputArea-output pre, .jp-RenderedText pre');
        return pre ? pre.textContent : '';""") or ""


def test_notebook_07_runs_in_jupyterlab_and_its_frame_browser_steps(jupyterlab, chromium):
    from selenium.webdriver.common.by import By

    driver = chromium
    out = _artifacts()
    driver.get(f"{jupyterlab['url']}/lab/tree/{NOTEBOOK}?token={jupyterlab['token']}")
    # JupyterLab up, the notebook open, its kernel started
    _wait(driver, lambda d: d.execute_script(
        "const a = window.jupyterapp; if (!a || !a.shell.currentWidget) return false;"
        "const s = a.shell.currentWidget.sessionContext;"
        "return !!(s && s.session && s.session.kernel && s.session.kernel.status === 'idle');"),
        180, "JupyterLab to open the notebook and start its kernel")
    driver.execute_script("window.jupyterapp.commands.execute('notebook:run-all-cells');")
    # every cell run: the widget browser is the last output to appear
    _wait(driver, lambda d: _browser_text(d).startswith("[0]"), 900,
          "the notebook to run and its frame browser to render frame 0")
    buttons = {b.text.strip(): b for b in driver.find_elements(By.CSS_SELECTOR, ".mmn-failure-browser button")}
    assert {"◀ previous", "next ▶"} <= set(buttons), f"browser buttons: {sorted(buttons)}"
    sliders = driver.find_elements(By.CSS_SELECTOR, ".mmn-failure-browser .widget-slider, "
                                                    ".mmn-failure-browser .jupyter-widget-slider")
    assert sliders, "the frame slider did not render"
    images = driver.find_elements(By.CSS_SELECTOR, ".mmn-failure-browser img")
    assert images, "the browser drew no figure"
    first_text, first_image = _browser_text(driver), images[0].get_attribute("src")
    driver.execute_script("arguments[0].scrollIntoView({block: 'start'});",
                          driver.find_element(By.CSS_SELECTOR, ".mmn-failure-browser"))
    driver.save_screenshot(str(out / "browser_frame0.png"))

    def figure(d):
        found = d.find_elements(By.CSS_SELECTOR, ".mmn-failure-browser img")
        return found[0].get_attribute("src") if found else None

    buttons["next ▶"].click()
    _wait(driver, lambda d: _browser_text(d).startswith("[1]") and figure(d) not in (None, first_image), 120,
          "'next' to draw frame 1")
    assert _browser_text(driver) != first_text                # a new record beside the new figure
    driver.save_screenshot(str(out / "browser_frame1.png"))

    driver.find_elements(By.XPATH, "//*[contains(@class, 'mmn-failure-browser')]//button"
                                   "[contains(., 'previous')]")[0].click()
    _wait(driver, lambda d: _browser_text(d).startswith("[0]"), 120, "'previous' to go back to frame 0")
    # no cell of the run raised
    errors = driver.find_elements(By.CSS_SELECTOR, "[data-mime-type='application/vnd.jupyter.stderr'] pre")
    tracebacks = [e.text for e in errors if "Traceback" in e.text or "Error" in e.text.split("\n")[0]]
    assert not tracebacks, tracebacks[0][:2000]
    assert (out / "browser_frame0.png").stat().st_size > 10_000 and (out / "browser_frame1.png").stat().st_size > 10_000
