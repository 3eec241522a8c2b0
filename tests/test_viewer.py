"""The browser viewer in real headless Chromium (Debian's chromium and chromium-driver, driven by Selenium).

`.ci/run` installs the browser when it is missing. MACFORMER_UPDATE_DOCS=1 also writes the screenshot to
docs/viewer.png, the picture the README shows.
"""

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
webdriver = pytest.importorskip("selenium.webdriver")
if not (shutil.which("chromium") and shutil.which("chromedriver")):
    pytest.skip("Debian's chromium and chromium-driver are not installed (.ci/run installs them)", allow_module_level=True)

from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

from macformer.benchmarks.serving import free_port, stop  # noqa: E402
from macformer.data import read_scenario, scenario_to_dict  # noqa: E402

from conftest import AV2_FIXTURE, REPO  # noqa: E402


@pytest.fixture(scope="module")
def server(tiny_onnx):
    """`macformer view` with the AV2 fixture preloaded, no browser of its own: the tiny model, or the bundled one
    when the docs' screenshot is written."""
    from macformer.runtime.predictor import bundled_model

    model = bundled_model() if os.environ.get("MACFORMER_UPDATE_DOCS") == "1" else tiny_onnx
    port = free_port()
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "macformer",
            "view",
            str(AV2_FIXTURE),
            "--no-browser",
            "--port",
            str(port),
            "--model",
            str(model),
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert f"http://127.0.0.1:{port}/viewer" in process.stderr.readline()
    for _ in range(300):
        try:
            if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.3)
    yield f"http://127.0.0.1:{port}"
    stop(process)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1280,800", f"--user-data-dir={tmp_path_factory.mktemp('chromium')}"):  # fmt: skip
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    yield driver
    driver.quit()


def _settled(browser, timeout=120) -> str:
    WebDriverWait(browser, timeout).until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-state") != "loading")
    return browser.find_element(By.TAG_NAME, "body").get_attribute("data-state")


def _body(browser, name: str) -> str:
    return browser.find_element(By.TAG_NAME, "body").get_attribute(name)


def test_the_viewer_draws_the_preloaded_scene_as_the_api_predicts_it(server, browser, tmp_path):
    response = httpx.get(f"{server}/viewer")
    assert response.status_code == 200 and "default-src 'self'" in response.headers["content-security-policy"]
    browser.get(f"{server}/viewer")
    assert _settled(browser) == "ready", browser.find_element(By.ID, "message").text
    scenario = scenario_to_dict(read_scenario(AV2_FIXTURE))
    answer = httpx.post(f"{server}/v1/predict", json={"scenario": scenario}, timeout=60).json()
    modes = sum(len(p["probabilities"]) for p in answer["predictions"])
    assert int(_body(browser, "data-drawn-modes")) == modes > 0
    assert int(_body(browser, "data-drawn-lanes")) == len(scenario["lanes"])
    shown = browser.execute_script("return window.viewer.predictions")
    for ours, theirs in zip(shown, answer["predictions"]):
        np.testing.assert_allclose(ours["trajectories"], theirs["trajectories"], atol=1e-6)

    picture = tmp_path / "viewer.png"
    browser.save_screenshot(str(picture))
    import matplotlib.image

    pixels = (matplotlib.image.imread(picture)[..., :3] * 255).astype(int).reshape(-1, 3)
    assert len(np.unique(pixels, axis=0)) > 50  # lanes, histories and modes in many colours, not a blank page
    if os.environ.get("MACFORMER_UPDATE_DOCS") == "1":
        shutil.copy(picture, REPO / "docs" / "viewer.png")

    errors = [entry for entry in browser.get_log("browser") if entry["level"] == "SEVERE"]
    assert not errors, errors


def test_the_slider_recomputes_the_predictions_at_its_step(server, browser):
    browser.get(f"{server}/viewer")
    assert _settled(browser) == "ready"
    step = 30
    browser.execute_script(
        "const s = document.getElementById('step'); s.value = arguments[0]; s.dispatchEvent(new Event('input'));", step
    )
    WebDriverWait(browser, 60).until(lambda d: d.execute_script("return window.viewer.step") == step)
    assert _settled(browser) == "ready"
    scenario = scenario_to_dict(read_scenario(AV2_FIXTURE))
    answer = httpx.post(f"{server}/v1/predict", json={"scenario": scenario, "current_step": step}, timeout=60).json()
    shown = browser.execute_script("return window.viewer.predictions")
    assert [p["track_id"] for p in shown] == [p["track_id"] for p in answer["predictions"]]
    for ours, theirs in zip(shown, answer["predictions"]):
        np.testing.assert_allclose(ours["trajectories"], theirs["trajectories"], atol=1e-6)
    assert "ms" in browser.find_element(By.ID, "latency").text  # each step's latency is on screen


def test_a_malformed_file_shows_an_error_not_a_blank_page(server, browser, tmp_path):
    browser.get(f"{server}/viewer")
    assert _settled(browser) == "ready"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "macformer.scenario/1", "num_timesteps": 5, "num_observed": 2, "tracks": "none"}))
    browser.find_element(By.ID, "file").send_keys(str(bad))
    assert _settled(browser) == "error"
    assert "tracks" in browser.find_element(By.ID, "message").text
    refused = tmp_path / "refused.json"
    doc = scenario_to_dict(read_scenario(AV2_FIXTURE))
    doc["tracks"][0]["vx"] = doc["tracks"][0]["vx"][:-1]  # the service names this one
    refused.write_text(json.dumps(doc))
    browser.find_element(By.ID, "file").send_keys(str(refused))
    WebDriverWait(browser, 60).until(lambda d: "refused" in d.find_element(By.ID, "message").text)
    assert _body(browser, "data-state") == "error" and "tracks.0" in browser.find_element(By.ID, "message").text
    assert httpx.get(f"{server}/v2/health/ready").status_code == 200  # the service is unaffected


def test_the_foxglove_scene_update_follows_its_schema(server, browser):
    jsonschema = pytest.importorskip("jsonschema")
    browser.get(f"{server}/viewer")
    assert _settled(browser) == "ready"
    update = browser.execute_script("return window.viewer.sceneUpdate()")
    schema = json.loads((REPO / "tests" / "foxglove_scene_update.schema.json").read_text())
    jsonschema.validate(update, schema)
    predicted = [e for e in update["entities"] if e["id"].startswith("prediction/")]
    assert predicted and all(len(e["lines"]) == 6 for e in predicted)


def test_the_api_docs_work_offline(server):
    page = httpx.get(f"{server}/docs")
    assert page.status_code == 200 and "default-src 'self'" in page.headers["content-security-policy"]
    assert "/docs/static/swagger-ui-bundle.js" in page.text and "http" not in page.text.split("<body>")[1]
    for asset in ("swagger-ui-bundle.js", "swagger-ui.css", "swagger-init.js"):
        assert httpx.get(f"{server}/docs/static/{asset}").status_code == 200, asset
