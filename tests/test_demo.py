"""The interactive demo (``src/demo.py``, ``gageo.demo``): a checkpoint trained here in a few steps, the page's
logic without a browser (messages for a missing / wrong checkpoint, bad uploads and missing data, prompts from
clicks, the three-prompt view reusing the encoder features), and the page itself served on a free local port
and driven in headless Chromium (marker ``browser``): load an example, click the query, see the answer; upload a
non-image, see the message.

The browser tests skip when Gradio, Selenium, Chromium or chromedriver is missing, except under
``GAGEO_REQUIRE_BROWSER=1`` (CI), where a missing one is a failure.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gageo.config import compose_config
from gageo.demo.app import DemoApp, DemoSettings, answer_fields, three_table
from gageo.demo.examples import load_examples
from gageo.demo.messages import without_server_folders
from gageo.demo.model import DemoError, load_model, no_checkpoint_message
from gageo.demo.session import (
    DemoSession,
    check_image_upload,
    parse_box,
    predict,
    predict_all_prompts,
    render_heatmap,
    render_query,
    render_tile,
    to_predictor_file,
)
from gageo.inference.requests import MIN_IMAGE_SIDE
from helpers.tiny import tiny_dataset, tiny_overrides

REQUIRE_BROWSER = os.environ.get("GAGEO_REQUIRE_BROWSER", "").strip().lower() not in ("", "0", "false", "no")
# where to keep a copy of the page after the click (GAGEO_DEMO_SCREENSHOT=path; none by default)
SCREENSHOT_COPY = os.environ.get("GAGEO_DEMO_SCREENSHOT")


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    return tiny_dataset(tmp_path_factory.mktemp("synthcity_demo"))


@pytest.fixture(scope="module")
def trained_ckpt(data_root, tmp_path_factory) -> Path:
    """The run folder of the engine's train job after three optimizer steps."""
    from gageo.engine.run import train

    out = tmp_path_factory.mktemp("demo_train_run")
    cfg = compose_config("train", [*tiny_overrides(data_root), "debug=limit", "trainer.max_epochs=1",
                                   "trainer.limit_train_batches=3", "trainer.limit_val_batches=1", "test=false",
                                   "logger=none", "callbacks.lr_monitor=null"], output_dir=out)
    train(cfg)
    assert (out / "checkpoints" / "last.ckpt").is_file()
    return out


@pytest.fixture(scope="module")
def app(trained_ckpt) -> DemoApp:
    return DemoApp(DemoSettings(ckpt_path=str(trained_ckpt), device="cpu", examples_per_split=6))


def _png(path: Path, size: tuple[int, int], seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 255, size=(size[1], size[0], 3), dtype=np.uint8))
    return path


# ---------------------------------------------------------------------------------------------- messages
def test_no_checkpoint_message_says_how_to_get_one(tmp_path):
    text = no_checkpoint_message(tmp_path / "outputs")
    assert "make train" in text and "outputs/train/runs/<timestamp>" in text and "ckpt_path=" in text
    run = tmp_path / "outputs" / "train" / "runs" / "2026-12-16_10-00-00"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(b"x")
    assert str(run) in no_checkpoint_message(tmp_path / "outputs")  # the run folders found are listed

    page = DemoApp(DemoSettings(ckpt_path=None, log_dir=str(tmp_path / "outputs")))
    assert page.model is None and "No checkpoint loaded" in page.model_message and str(run) in page.model_message
    with pytest.raises(DemoError, match="No checkpoint is loaded"):
        page.need_model()


def test_no_checkpoint_message_gives_a_quick_run_that_composes():
    """The quickest way to a usable checkpoint on a CPU laptop: the main job and a one-epoch run, with how long
    each takes and how to point the demo at the run folder; the quick command is a valid train config."""
    text = no_checkpoint_message()
    assert "make train" in text and "min on a 2-core CPU" in text
    quick = re.search(r"`(?:\.venv/bin/)?python src/train\.py ([^`]+)`", text)
    assert quick, text
    cfg = compose_config("train", quick.group(1).split())
    assert cfg.trainer.max_epochs == 1 and cfg.train
    demo = re.search(r"`(?:\.venv/bin/)?python src/demo\.py ([^`]+)`", text)
    assert demo and "ckpt_path=outputs/train/runs/<timestamp>" in demo.group(1), text
    demo_cfg = compose_config("demo", [o.replace("<timestamp>", "2026-12-24_10-00-00") for o in demo.group(1).split()])
    assert demo_cfg.ckpt_path == "outputs/train/runs/2026-12-24_10-00-00"
    # typing the path into the page: the page reads run folders only under files_dir
    assert "files_dir=outputs" in text


def test_wrong_checkpoint_is_a_message_and_keeps_the_loaded_model(app, tmp_path):
    with pytest.raises(DemoError, match="Cannot use this checkpoint.*no checkpoint file or folder"):
        load_model(tmp_path / "nothing.ckpt")
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"this is not a torch file")
    with pytest.raises(DemoError, match="Cannot use this checkpoint"):
        load_model(garbage)
    other = tmp_path / "other_model.pt"
    torch.save({"encoder.weight": torch.zeros(3, 3)}, other)  # a torch file, but no GAGeo
    with pytest.raises(DemoError, match="Cannot use this checkpoint.*GAGeo"):
        load_model(other)

    page = DemoApp(DemoSettings(ckpt_path=str(garbage)))
    assert page.model is None and page.model_message.startswith("**Error:** Cannot use this checkpoint")
    assert "make train" in page.model_message  # and how to get a good one

    before = app.model
    app.load(str(garbage))
    assert app.model is before and "Still using the model loaded before" in app.model_message
    app.load(str(before.checkpoint))  # back to a clean state for the other tests
    assert app.model_message.startswith("**Model**")


def test_model_says_device_precision_and_data_folder(app, data_root):
    model = app.model
    assert model.device.startswith("cpu") and model.precision.startswith("float32")
    assert model.data_root == data_root and model.predictor.image_size == 112
    assert "device" in model.describe() and "precision" in model.describe()


def test_bad_uploads_get_clear_messages(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not an image")
    with pytest.raises(DemoError, match=r"query upload 'notes.txt' is not an image"):
        check_image_upload(text, "query")
    small = _png(tmp_path / "small.png", (MIN_IMAGE_SIDE - 1, 200))
    with pytest.raises(DemoError, match=rf"too small: {MIN_IMAGE_SIDE - 1}×200 pixels.*at least {MIN_IMAGE_SIDE} px"):
        check_image_upload(small, "satellite tile")
    with pytest.raises(DemoError, match="No query file was received"):
        check_image_upload(None, "query")
    ok = _png(tmp_path / "ok.png", (MIN_IMAGE_SIDE, MIN_IMAGE_SIDE))
    assert check_image_upload(ok, "query").shape == (MIN_IMAGE_SIDE, MIN_IMAGE_SIDE, 3)

    session = DemoSession(base=tmp_path / "sessions")
    with pytest.raises(DemoError, match="is not an image"):
        session.upload_query(text)
    assert session.query is None  # nothing kept from a refused upload
    with pytest.raises(DemoError, match="Pick an example from the gallery, or upload"):
        session.click(10, 10, "point")
    session.upload_query(ok)
    with pytest.raises(DemoError, match="Upload a satellite tile too"):
        session.click(10, 10, "point")
    wrong_mask = _png(tmp_path / "mask.png", (40, 40))
    with pytest.raises(DemoError, match="mask cannot be used.*40x40 but the query image is 32x32"):
        session.upload_mask(wrong_mask)
    for bad in ("1, 2, 3", "a, b, c, d", "1, 2, 0, 4"):
        with pytest.raises(DemoError, match="box"):
            parse_box(bad)
    session.close()
    assert not any((tmp_path / "sessions").iterdir())


def test_upload_messages_name_the_users_file_not_the_server_path(tmp_path):
    """Gradio keeps an upload as <temp>/gradio/<hash>/<the user's file name>: a message names the file the user
    chose (its base name), never the server's temporary path (issue 33)."""
    server = tmp_path / "gradio" / "3f9c0d1e2b"
    server.mkdir(parents=True)
    text = server / "notes.png"
    text.write_text("not an image")
    small = _png(server / "icon.png", (MIN_IMAGE_SIDE - 1, MIN_IMAGE_SIDE))
    query = _png(server / "street.png", (64, 48))
    empty = server / "blank_mask.png"
    cv2.imwrite(str(empty), np.zeros((48, 64), np.uint8))
    said = []
    session = DemoSession(base=tmp_path / "sessions")
    for upload, path in ((session.upload_query, text), (session.upload_query, small),
                         (session.upload_reference, text), (session.upload_reference, small)):
        with pytest.raises(DemoError) as err:
            upload(path)
        said.append((path.name, str(err.value)))
    session.upload_query(query)
    for path in (_png(server / "my_mask.png", (40, 40)), text, empty):  # wrong size, not an image, empty
        with pytest.raises(DemoError, match="This mask cannot be used") as err:
            session.upload_mask(path)
        said.append((path.name, str(err.value)))
    for name, message in said:
        assert f"'{name}'" in message and "/" not in message and str(tmp_path) not in message, message
        assert "\n" not in message  # one line
    session.close()
    # and the page's net under every message: a path inside the uploads' (or sessions') folder is cut to its name
    said = f"cannot read {server / 'my photo.png'}: truncated"
    assert without_server_folders(said, [tmp_path / "gradio"]) == "cannot read my photo.png: truncated"


def test_upload_files_are_named_by_content(tmp_path):
    a = _png(tmp_path / "a.png", (64, 48), seed=1)
    b = tmp_path / "b.png"
    shutil.copyfile(a, b)
    folder = tmp_path / "session"
    assert to_predictor_file(a, folder, "query") == to_predictor_file(b, folder, "query")  # same bytes, same file
    mask = np.zeros((48, 64), bool)
    mask[10:20, 5:30] = True
    path = to_predictor_file(mask, folder, "mask")
    assert path.suffix == ".png" and np.array_equal(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0, mask)


def test_examples_come_from_the_checkpoints_data_folder(app, data_root, tmp_path):
    assert len(app.examples) == 12 and len(app.thumbnails) == 12
    assert {e.split for e in app.examples} == {"test", "unseen_test"}
    assert {e.setup for e in app.examples} == {"d2s", "g2s"}
    ex = app.examples[0]
    assert ex.query.is_file() and ex.reference.is_file() and ex.gt_mask().any() and ex.query_mask().any()
    with pytest.raises(DemoError, match=r"python -m gageo.synthcity generate out=.*missing.*cities=1"):
        load_examples(tmp_path / "missing", synthcity={"cities": 1})
    page = DemoApp(DemoSettings(data_root=str(tmp_path / "missing")), model=app.model)  # data_root= override
    assert page.examples == [] and "python -m gageo.synthcity generate" in page.examples_message


# ---------------------------------------------------------------------------------------------- prompts + answers
def test_click_point_and_box_then_answer(app, tmp_path):
    session = app.new_session()
    ex = app.examples[0]
    session.use_example(ex)
    image, f = render_query(session, 320, "point")
    assert image.shape[0] == 320 and f == pytest.approx(320 / session.query_rgb.shape[0])
    assert session.click(*ex.point, "point") == "point"
    answer = predict(app.model, session, "point")
    r = answer.result
    assert r["prompt"]["point"] == pytest.approx(list(ex.point))
    assert 0 <= r["score"] <= 1 and 0 <= r["box_iou"] <= 1 and 0 <= r["mask_iou"] <= 1
    fields = answer_fields(answer, has_truth=True)
    assert fields["score"] == f"{r['score']:.3f}" and fields["iou"] == f"{r['box_iou']:.3f}" and "ms" in fields["time"]
    tile = render_tile(session, answer, 320)
    assert tile.shape[0] == 320 and not np.array_equal(tile, render_tile(session, None, 320))
    assert render_heatmap(session, answer, 320).shape == tile.shape

    assert session.click(10, 10, "box") is None and session.corner == (10, 10)  # first corner
    with pytest.raises(DemoError, match="same point"):
        session.click(10.2, 10.4, "box")
    session.click(40, 5, "box")
    assert session.click(12, 60, "box") == "box" and session.box == (12, 5, 28, 55)
    assert predict(app.model, session, "box").result["prompt"]["box"] == [12, 5, 28, 55]
    session.close()


def test_three_prompts_reuse_the_encoder_features(app):
    net = app.model.predictor.net
    calls = []
    original = net.encode

    def counting(query_image, reference_image):
        calls.append(query_image.shape[0] + reference_image.shape[0])
        return original(query_image, reference_image)

    session = app.new_session()
    session.use_example(app.examples[5])
    app.model.predictor._cache.clear()  # a pair never seen, as for a visitor's first click
    net.encode = counting
    try:
        answers, seconds, encoded, missing = predict_all_prompts(app.model, session)
    finally:
        del net.encode
    assert [a.prompt_type for a in answers] == ["point", "box", "mask"] and missing == []
    assert len(calls) == 1 and encoded == 2  # one encoder pass over the query and the tile, for three prompts
    assert [a.encoded_images for a in answers] == [2, 0, 0]
    assert all(a.box_iou is not None for a in answers)
    assert "the encoder ran on 2 image(s)" in three_table(answers, seconds, encoded, missing, True)

    # the reused features give the answers of three independent forwards
    from gageo.inference import Predictor, make_request

    plain = Predictor(net, cache_features=False)
    ex = app.examples[5]
    for a in answers:
        prompt = {"point": ex.point, "box": ex.box, "mask": str(session.mask)}[a.prompt_type]
        alone = plain.predict([make_request(ex.query, ex.reference, **{a.prompt_type: prompt})])[0]
        assert alone["score"] == pytest.approx(a.score, abs=1e-5)
        assert alone["box_xyxy"] == pytest.approx(a.result["box_xyxy"], abs=1e-3)
    session.close()


# ---------------------------------------------------------------------------------------------- in a browser
def _missing(what: str) -> None:
    message = f"{what} (GAGEO_REQUIRE_BROWSER=1 turns this skip into a failure)"
    if REQUIRE_BROWSER:
        pytest.fail(message, pytrace=False)
    pytest.skip(reason=message)


def _chromium() -> tuple[str, str]:
    binary = os.environ.get("GAGEO_CHROMIUM") or next(
        (p for p in (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")) if p), None)
    driver = os.environ.get("GAGEO_CHROMEDRIVER") or shutil.which("chromedriver")
    if not binary or not driver:
        _missing("Chromium and chromedriver are needed: apt-get install chromium chromium-driver")
    return binary, driver


@pytest.fixture(scope="module")
def page_url(app):
    try:
        import gradio  # noqa: F401
    except ImportError:
        _missing('Gradio is not installed: pip install -e ".[demo]"')
    from gageo.demo.app import launch

    blocks, url = launch(app, "127.0.0.1", 0, block=False, quiet=True)
    yield url
    blocks.close()


@pytest.fixture(scope="module")
def browser(page_url):
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        _missing('Selenium is not installed: pip install -e ".[browser]"')
    binary, driver_path = _chromium()
    options = Options()
    options.binary_location = binary
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1400,1900"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    yield driver
    driver.quit()


def _open(browser, url):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    browser.get(url)
    wait = WebDriverWait(browser, 30)
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#demo-gallery .thumbnail-item"))
    return wait


def _value(browser, elem_id: str) -> str:
    from selenium.webdriver.common.by import By

    return browser.find_element(By.CSS_SELECTOR, f"#{elem_id} textarea, #{elem_id} input").get_attribute("value")


def _src(browser, elem_id: str) -> str | None:
    from selenium.webdriver.common.by import By

    images = browser.find_elements(By.CSS_SELECTOR, f"#{elem_id} img")
    return images[0].get_attribute("src") if images else None


@pytest.mark.browser
def test_browser_example_click_shows_the_answer(app, browser, page_url, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    wait = _open(browser, page_url)
    browser.find_elements(By.CSS_SELECTOR, "#demo-gallery .thumbnail-item")[0].click()
    wait.until(lambda d: _src(d, "demo-query") and _src(d, "demo-tile") and _src(d, "demo-truth"))
    assert "Loaded example" in browser.find_element(By.ID, "demo-status").text
    plain_tile = _src(browser, "demo-tile")
    assert _value(browser, "demo-score") == "" and _value(browser, "demo-iou") == ""

    # click the example's own point prompt on the displayed query
    query = browser.find_element(By.CSS_SELECTOR, "#demo-query img")
    natural = int(query.get_attribute("naturalWidth")), int(query.get_attribute("naturalHeight"))
    shown = query.size["width"], query.size["height"]
    ex = app.examples[0]
    scale = 320 / app.examples[0].query_mask().shape[0]  # display height / query height
    x, y = (v * scale * s / n for v, s, n in zip(ex.point, shown, natural))
    ActionChains(browser).move_to_element_with_offset(query, x - shown[0] / 2, y - shown[1] / 2).click().perform()
    started = time.perf_counter()
    wait.until(lambda d: _value(d, "demo-score") and _src(d, "demo-tile") != plain_tile)
    waited = time.perf_counter() - started

    score, iou = float(_value(browser, "demo-score")), float(_value(browser, "demo-iou"))
    assert 0 <= score <= 1 and 0 <= iou <= 1
    assert _value(browser, "demo-mask-iou") and "px" in _value(browser, "demo-camera")
    assert "ms" in _value(browser, "demo-time") and _src(browser, "demo-heatmap")
    assert "point prompt: score" in browser.find_element(By.ID, "demo-status").text
    assert "cpu" in browser.find_element(By.ID, "demo-model").text
    new_tile = browser.find_element(By.CSS_SELECTOR, "#demo-tile img")
    wait.until(lambda d: int(new_tile.get_attribute("naturalWidth") or 0) > 0)  # the drawn tile has loaded
    shot = tmp_path / "demo_after_click.png"
    browser.save_screenshot(str(shot))
    if SCREENSHOT_COPY:
        shutil.copyfile(shot, SCREENSHOT_COPY)
    print(f"\nprediction: {_value(browser, 'demo-time')}; click -> answer on the page {waited:.2f} s; "
          f"screenshot {shot}" + (f" (copy {SCREENSHOT_COPY})" if SCREENSHOT_COPY else ""))


@pytest.mark.browser
def test_browser_non_image_upload_shows_the_message(browser, page_url, tmp_path):
    from selenium.webdriver.common.by import By

    wait = _open(browser, page_url)
    bad = tmp_path / "holiday.jpg"
    bad.write_text("this is text, not a JPEG")
    upload = browser.find_element(By.CSS_SELECTOR, 'input[data-testid="Upload query image-upload-button"]')
    upload.send_keys(str(bad))
    wait.until(lambda d: "not an image" in d.find_element(By.ID, "demo-status").text)
    text = browser.find_element(By.ID, "demo-status").text
    assert "The query upload 'holiday.jpg' is not an image" in text and "Traceback" not in browser.page_source

    small = _png(tmp_path / "icon.png", (20, 20))
    upload.send_keys(str(small))
    wait.until(lambda d: "too small" in d.find_element(By.ID, "demo-status").text)
    assert f"at least {MIN_IMAGE_SIDE} px per side" in browser.find_element(By.ID, "demo-status").text


# what covers a point of an image: every element made hit-testable for the check (a label badge drawn over the
# image ignores the pointer, but the user still cannot see through it), and of the elements above the image at
# that point those that paint something (visible, with a background, an image or text of their own: a hidden
# status overlay or an empty wrapper covers nothing). The points are fractions of the drawn picture
# (object-fit: contain); the answer lists the covered points.
_COVERED_JS = """
const [img, points] = arguments;
img.scrollIntoView({block: 'center'});
const style = document.createElement('style');
style.textContent = '* { pointer-events: auto !important; }';
document.head.appendChild(style);
const paints = el => {
  if (!el.checkVisibility({checkOpacity: true, checkVisibilityCSS: true})) return false;
  if (['IMG', 'svg', 'CANVAS', 'VIDEO', 'INPUT', 'BUTTON', 'TEXTAREA'].includes(el.tagName)) return true;
  const s = getComputedStyle(el);
  if (s.backgroundImage !== 'none') return true;
  if (!/^(transparent|rgba\\(.*, 0\\))$/.test(s.backgroundColor)) return true;
  return [...el.childNodes].some(n => n.nodeType === 3 && n.textContent.trim());
};
try {
  const r = img.getBoundingClientRect(), nw = img.naturalWidth, nh = img.naturalHeight;
  const f = Math.min(r.width / nw, r.height / nh), dx = (r.width - nw * f) / 2, dy = (r.height - nh * f) / 2;
  return points.map(([u, v]) => {
    const x = r.left + dx + u * nw * f, y = r.top + dy + v * nh * f, stack = document.elementsFromPoint(x, y);
    const at = stack.indexOf(img), above = (at < 0 ? stack : stack.slice(0, at)).filter(paints);
    if (at >= 0 && !above.length) return null;
    return `(${u.toFixed(2)}, ${v.toFixed(2)}) under ${above.length ? above[0].outerHTML.slice(0, 160) : 'not the image'}`;
  }).filter(Boolean);
} finally { style.remove(); }
"""


@pytest.mark.browser
def test_browser_nothing_covers_the_images_the_answer_is_drawn_on(app, browser, page_url):
    """No label, caption or button lies over the query, the answer tile, the ground truth, the heatmap or the
    three prompts' tiles (issue 33: the tile's label hid a camera near the top-left): the whole picture is
    checked, its top-left corner included, and the predicted camera marker's area on the tile and heatmap."""
    from selenium.webdriver.common.by import By

    wait = _open(browser, page_url)
    browser.find_elements(By.CSS_SELECTOR, "#demo-gallery .thumbnail-item")[0].click()
    wait.until(lambda d: _src(d, "demo-query") and _src(d, "demo-tile") and _src(d, "demo-truth"))
    browser.find_element(By.ID, "demo-run-all").click()
    wait.until(lambda d: _value(d, "demo-score") and _src(d, "demo-heatmap")
               and len(d.find_elements(By.CSS_SELECTOR, "#demo-three img")) == 3)
    wait.until(lambda d: all(int(i.get_attribute("naturalWidth") or 0) > 0 for i in d.find_elements(
        By.CSS_SELECTOR, "#demo-query img, #demo-tile img, #demo-truth img, #demo-heatmap img, #demo-three img")))

    grid = [(u, v) for u in (0.01, 0.04, 0.1, 0.2, 0.35, 0.5, 0.65, 0.8, 0.9, 0.96, 0.99)
            for v in (0.01, 0.04, 0.1, 0.2, 0.35, 0.5, 0.65, 0.8, 0.9, 0.96, 0.99)]
    tile_h, tile_w = cv2.imread(str(app.examples[0].reference)).shape[:2]
    cx, cy = (float(v) for v in _value(browser, "demo-camera").split(")")[0].strip("(").split(","))
    # the camera marker and around it (its disc is a few display pixels wide)
    marker = [(min(max(cx / tile_w + du, 0.0), 1.0), min(max(cy / tile_h + dv, 0.0), 1.0))
              for du in (-0.02, 0, 0.02) for dv in (-0.02, 0, 0.02)]
    covered = {}
    images = [(f"#{i} img", browser.find_element(By.CSS_SELECTOR, f"#{i} img"))
              for i in ("demo-query", "demo-tile", "demo-truth", "demo-heatmap")]
    images += [(f"#demo-three img[{k}]", e) for k, e in enumerate(browser.find_elements(By.CSS_SELECTOR, "#demo-three img"))]
    for name, img in images:
        points = grid + (marker if name in ("#demo-tile img", "#demo-heatmap img") else [])
        hidden = browser.execute_script(_COVERED_JS, img, points)
        if hidden:
            covered[name] = hidden[:3] + ([f"... {len(hidden) - 3} more"] if len(hidden) > 3 else [])
    print(f"\ncamera marker at ({cx:.1f}, {cy:.1f}) px of a {tile_w}x{tile_h} tile")
    assert not covered, "covered points:\n" + "\n".join(f"{k}: {v}" for k, v in covered.items())


@pytest.mark.browser
def test_browser_run_error_shows_next_to_the_run_button(browser, page_url):
    """On a laptop-sized window, scrolled down to the Run button: Run with no query shows its error inside the
    viewport, not above the fold (issue 33)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    browser.set_window_size(1280, 720)
    try:
        _open(browser, page_url)
        run = browser.find_element(By.ID, "demo-run")
        browser.execute_script("arguments[0].scrollIntoView({block: 'end'})", run)
        run.click()
        status = browser.find_element(By.ID, "demo-status")
        WebDriverWait(browser, 30).until(lambda d: "Error" in status.text)
        assert "Pick an example from the gallery, or upload" in status.text

        def in_view(element) -> bool:
            top, bottom, height = browser.execute_script(
                "const r = arguments[0].getBoundingClientRect(); return [r.top, r.bottom, innerHeight];", element)
            return top >= 0 and bottom <= height

        try:
            WebDriverWait(browser, 5).until(lambda d: in_view(status) and in_view(run))
        except Exception:  # noqa: BLE001 - the assertion below says where they are
            pass
        where = browser.execute_script(
            "return [innerHeight, scrollY, ...Array.from(arguments).map(e => [Math.round(e.getBoundingClientRect().top),"
            " Math.round(e.getBoundingClientRect().bottom)])];", status, run)
        assert in_view(status) and in_view(run), f"viewport height, scrollY, status and Run [top, bottom]: {where}"
    finally:
        browser.set_window_size(1400, 1900)


@pytest.mark.browser
def test_browser_bad_mask_upload_names_the_users_file(browser, page_url, tmp_path):
    from selenium.webdriver.common.by import By

    wait = _open(browser, page_url)
    browser.find_elements(By.CSS_SELECTOR, "#demo-gallery .thumbnail-item")[0].click()
    wait.until(lambda d: _src(d, "demo-query"))
    upload = browser.find_element(By.CSS_SELECTOR, 'input[data-testid="Upload mask PNG-upload-button"]')
    upload.send_keys(str(_png(tmp_path / "my_mask.png", (40, 40))))
    wait.until(lambda d: "mask cannot be used" in d.find_element(By.ID, "demo-status").text)
    text = browser.find_element(By.ID, "demo-status").text
    assert "'my_mask.png' is 40x40" in text and "/" not in text, text  # the user's file, no server path
