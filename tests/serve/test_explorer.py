"""The browser explorer (pipeline/serve/static), driven in headless Chromium with Playwright: the
page loads and shows a render, moving an AU slider, a gaze slider and a preset button changes
the image, and the saved recipe (design row and preset) round-trips through
pipeline.render.design and pipeline.model.facs; the identity sliders over a (made-up) rig basis
change the image and reset the mix, and their recipe is refused as a design row.

Needs Debian's ``chromium`` (``apt-get install chromium``; or $FACESTIM_CHROMIUM naming a
Chromium binary) and the ``playwright`` wheel (``pip install 'facestim[browser]'``; its own
browser download is not used). Skipped, with the reason, where either is missing
(``FACESTIM_BROWSER_TESTS=1 scripts/setup.sh`` installs both)."""

from __future__ import annotations

import json
import os
import shutil

import pytest

CHROMIUM = os.environ.get("FACESTIM_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (apt-get install chromium, or set "
                                                          "FACESTIM_CHROMIUM): the explorer's browser test needs one")
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install "
                                                             "'facestim[browser]')")
TIMEOUT_MS = 240_000


@pytest.fixture(scope="module")
def page(server, basis):
    server.engine.basis = basis  # the identity sliders (made-up k = 2 basis of conftest)
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                    args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        page = browser.new_page()
        page.set_default_timeout(TIMEOUT_MS)
        errors = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(server.url + "/")
        page.wait_for_function("document.getElementById('image').dataset.loaded >= 1")
        page.errors = errors
        yield page
        browser.close()


def _loaded(page) -> int:
    return int(page.get_attribute("#image", "data-loaded"))


def _pixels(page) -> str:
    """The shown image's pixels as a PNG data URL (drawn into a canvas)."""
    return page.evaluate("""() => { const i = document.getElementById('image'); const c = document.createElement('canvas');
        c.width = i.naturalWidth; c.height = i.naturalHeight; c.getContext('2d').drawImage(i, 0, 0);
        return c.toDataURL('image/png'); }""")


def _change(page, action) -> None:
    """Do ``action`` and wait until the image shows the render of the controls' final state."""
    before = _loaded(page)
    action()
    page.wait_for_function(f"document.getElementById('image').dataset.loaded > {before} && !document.querySelector"
                           "('#status').textContent.startsWith('rendering')")
    page.wait_for_timeout(100)
    page.wait_for_function("!document.querySelector('#status').textContent.startsWith('rendering')")


def test_sliders_change_the_image_and_the_recipe_round_trips(page, project):
    from pipeline.model.facs import load_presets, resolve
    from pipeline.render.design import load_design

    _change(page, lambda: (page.select_option("#size", "64"), page.fill("#spp", "2")))
    assert page.evaluate("document.getElementById('image').naturalWidth") == 64
    assert page.locator("#au-AU12_L").count() == 1 and page.locator("#au-AU01").count() == 1
    neutral = _pixels(page)

    _change(page, lambda: page.fill("#au-AU12_L", "1"))
    assert page.input_value("#au-AU12_R") == "1"  # L and R move together by default
    smile = _pixels(page)
    assert smile != neutral

    page.uncheck("#link-sides")
    _change(page, lambda: page.fill("#au-AU12_R", "0.2"))
    assert page.input_value("#au-AU12_L") == "1"
    assert _pixels(page) != smile

    _change(page, lambda: page.click("#preset-surprise"))
    assert float(page.input_value("#au-AU26")) == 0.75 and float(page.input_value("#au-AU12_L")) == 0
    surprise = _pixels(page)

    _change(page, lambda: (page.select_option("#gaze-mode", "angles"), page.fill("#gaze-azimuth", "30")))
    assert _pixels(page) != surprise
    assert "error" not in page.text_content("#status") and not page.errors

    recipe = json.loads(page.evaluate("JSON.stringify(recipe())"))
    assert recipe["gaze"] == {"azimuth": 30, "elevation": 0, "distance": 700} and recipe["size"] == 64

    page.fill("#save-name", "browsed")
    page.click("#save-design")
    page.wait_for_function("document.getElementById('saved').dataset.kind === 'design'")
    saved = json.loads(page.text_content("#saved"))
    design = load_design(saved["path"])
    row = design.rows()[0]
    tokens = page.evaluate("Object.keys(recipe().expression)")
    expected = resolve(recipe["expression"], tokens)
    assert dict(design.expressions[row.expression].weights) == expected
    assert row.identity == recipe["face"] and design.gaze[row.gaze].azimuth == 30
    assert design.gaze[row.gaze].distance == 700
    assert (design.render.width, design.render.spp) == (64, 2)

    page.click("#save-preset")
    page.wait_for_function("document.getElementById('saved').dataset.kind === 'preset' && "
                           "document.getElementById('preset-browsed') !== null")
    presets = load_presets(project / "presets.toml")
    assert resolve("browsed", tokens, presets={**presets}) == expected
    shown = _pixels(page)
    _change(page, lambda: page.click("#preset-neutral"))
    _change(page, lambda: page.click("#preset-browsed"))
    assert _pixels(page) == shown  # the saved preset renders the same image

    _change(page, lambda: page.fill("#blend-face_b", "1"))
    assert json.loads(page.evaluate("JSON.stringify(recipe())"))["blend"] == {"face_b": 1}
    assert _pixels(page) != shown
    page.click("#save-design")  # a mix has no rig: refused with the reason, nothing saved
    page.wait_for_function("document.getElementById('error').textContent.includes('identity mix')")
    assert not page.errors

    mixed = _pixels(page)
    assert page.locator("#identity-sex").count() == 1 and page.locator("#identity-age").count() == 0
    _change(page, lambda: page.fill("#identity-shape-0", "2"))  # the rig basis: resets the mix
    sent = json.loads(page.evaluate("JSON.stringify(recipe())"))
    assert "blend" not in sent and sent["identity"] == {"shape": [2], "sex": 0, "age": 0}
    wide = _pixels(page)
    assert wide not in (mixed, shown)
    _change(page, lambda: page.fill("#identity-sex", "1"))
    assert _pixels(page) != wide
    page.click("#save-design")  # a basis identity has no rig: refused with the command that makes one
    page.wait_for_function("document.getElementById('error').textContent.includes('--coefficients')")
    assert not page.errors
