"""The Gradio page: query and satellite tile (uploads or the gallery of SynthCity examples), the prompt by a
click (point), two clicks or four numbers (box) or the example's mask, the answer drawn on the tile beside the
ground truth and the position heatmap, the objectness score, IoU, camera and timing fields, and a view that runs
all three prompts on the same encoder features.

``DemoApp`` holds what is shared (the model, the examples, the settings); the per-visitor state is a
``gageo.demo.session.DemoSession`` in a ``gr.State``. Every event handler goes through ``_guard``: a user
mistake (``DemoError``) or any unexpected failure becomes one line in the status box, never a stack trace.
"""

from __future__ import annotations

import atexit
import functools
import logging
import shutil
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gageo.demo.examples import Example, load_examples, thumbnail
from gageo.demo.files import checkpoint_from_page, page_folders, upload_folder, upload_path
from gageo.demo.layout import SHOW_ERROR_JS, ThreeView, captioned_image
from gageo.demo.messages import answer_fields, three_table, without_server_folders
from gageo.demo.model import DemoError, DemoModel, load_model, no_checkpoint_message
from gageo.demo.session import (
    PROMPTS,
    Answer,
    DemoSession,
    predict,
    predict_all_prompts,
    render_heatmap,
    render_query,
    render_tile,
    render_truth,
)

try:  # the optional ``demo`` extra; a module global so that Gradio resolves the handlers' gr.SelectData hints
    import gradio as gr
except ImportError:  # pragma: no cover - the page says how to install it
    gr = None

log = logging.getLogger(__name__)

__all__ = ["DemoApp", "DemoSettings", "answer_fields", "build_app", "free_port", "gradio_missing_message", "launch",
           "three_table"]

GRADIO_MISSING = ("The demo needs Gradio, an optional extra: `pip install -e \".[demo]\"` "
                  "(or `.venv/bin/pip install -e \".[demo]\"`).")


def gradio_missing_message() -> str | None:
    """None when Gradio imports, else how to install it."""
    return GRADIO_MISSING if gr is None else None


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


@dataclass
class DemoSettings:
    ckpt_path: str | None = None
    net: dict[str, Any] = field(default_factory=dict)
    allow_pickle: bool = False
    device: str = "auto"
    data_root: str | None = None
    splits: Sequence[str] = ("test", "unseen_test")
    examples_per_split: int = 6
    display_height: int = 320
    thumbnail_height: int = 96
    cache_size: int = 64
    log_dir: str | None = None  # where run folders are looked for (the no-checkpoint message)
    files_dir: str | None = None  # the one server folder the page may read (None: the examples folder)


class DemoApp:
    """What all visitors share: the settings, the model (None until a checkpoint loads), the examples, the
    messages about them, and the folder that holds the sessions' files (removed at exit)."""

    def __init__(self, settings: DemoSettings, model: DemoModel | None = None) -> None:
        self.settings = settings
        self.model: DemoModel | None = model
        self.model_message = ""
        self.examples: list[Example] = []
        self.examples_message = ""
        self.thumbnails: list[tuple[np.ndarray, str]] = []
        self.lock = threading.Lock()  # one prediction at a time (the Predictor's cache is not thread-safe)
        self.base = Path(tempfile.mkdtemp(prefix="gageo-demo-"))
        atexit.register(shutil.rmtree, self.base, True)
        if model is None and settings.ckpt_path:
            self.load(settings.ckpt_path)
        elif model is None:
            self.model_message = no_checkpoint_message(settings.log_dir)
        else:
            self._after_load()

    # ------------------------------------------------------------------ model and examples
    def load(self, ckpt_path: str | None) -> None:
        """Load a checkpoint (keeping the current model when it fails) and the examples of its data folder."""
        if not str(ckpt_path or "").strip() and self.model is None:
            self.model_message = no_checkpoint_message(self.settings.log_dir)
            return
        try:
            model = load_model(ckpt_path, self.settings.net, self.settings.device, self.settings.allow_pickle,
                               self.settings.cache_size)
        except DemoError as err:
            self._refuse(str(err))
            return
        with self.lock:
            self.model = model
        self._after_load()

    def _refuse(self, message: str) -> None:
        still = (f"Still using the model loaded before: {self.model.describe()}" if self.model
                 else no_checkpoint_message(self.settings.log_dir))
        self.model_message = f"**Error:** {message}\n\n{still}"

    def page_folders(self) -> list[Path]:  # the folders the page may read files from (gageo.demo.files)
        return page_folders(self.settings.files_dir, self.settings.data_root or (self.model and self.model.data_root))

    def load_from_page(self, text: str | None) -> None:  # a checkpoint typed into the page: only from those
        checkpoint_from_page(text, self.page_folders(), self.load, self._refuse)

    def _after_load(self) -> None:
        assert self.model is not None
        self.model_message = self.model.describe()
        root = self.settings.data_root or self.model.data_root
        try:
            self.examples = load_examples(root, self.settings.splits, self.settings.examples_per_split,
                                          self.model.synthcity_settings)
            self.thumbnails = [(thumbnail(e, self.settings.thumbnail_height), e.label) for e in self.examples]
            self.examples_message = (f"{len(self.examples)} examples from `{root}` "
                                     f"({', '.join(self.settings.splits)}): click one to load it.")
        except DemoError as err:
            self.examples, self.thumbnails, self.examples_message = [], [], f"**Error:** {err}"
        except Exception as err:  # noqa: BLE001 - a broken data folder must not stop the page
            log.exception("reading the examples failed")
            self.examples, self.thumbnails = [], []
            self.examples_message = f"**Error:** The examples of `{root}` cannot be read ({type(err).__name__}: {err})."

    def need_model(self) -> DemoModel:
        if self.model is None:
            raise DemoError("No checkpoint is loaded yet. " + no_checkpoint_message(self.settings.log_dir))
        return self.model

    def new_session(self) -> DemoSession:
        return DemoSession(base=self.base, allowed_folders=self.page_folders)

    def page_text(self, message: str) -> str:  # a message for the page: uploads named as the visitor chose them
        return without_server_folders(message, [upload_folder(), self.base])


# ---------------------------------------------------------------------------------------------- the page
def build_app(app: DemoApp):
    """The ``gr.Blocks`` page of ``app``."""
    if gr is None:
        raise DemoError(GRADIO_MISSING)
    h = app.settings.display_height
    with gr.Blocks(title="GAGeo demo", analytics_enabled=False, fill_width=True) as blocks:
        state = gr.State(None, delete_callback=lambda s: s.close() if isinstance(s, DemoSession) else None)
        gr.Markdown("## GAGeo: find the building of a street-level or drone photo in a satellite tile\n"
                    "Pick an example or upload a query and a satellite tile, then click the building on the query.")
        model_info = gr.Markdown(app.model_message, elem_id="demo-model")
        with gr.Accordion("Checkpoint", open=app.model is None):
            with gr.Row():
                ckpt = gr.Textbox(str(app.model.checkpoint) if app.model else (app.settings.ckpt_path or ""),
                                  label="checkpoint (.ckpt file or run folder outputs/train/runs/<timestamp>)",
                                  elem_id="demo-ckpt", scale=4)
                load_btn = gr.Button("Load checkpoint", elem_id="demo-load", scale=1)
        examples_info = gr.Markdown(app.examples_message, elem_id="demo-examples-info")
        gallery = gr.Gallery(app.thumbnails, label="Examples (SynthCity test = seen, unseen_test = unseen)",
                             show_label=False, elem_id="demo-gallery", columns=6, height="auto", allow_preview=False,
                             format="png", object_fit="contain", interactive=False)
        with gr.Row():  # no image has a label over it: each one's caption is above it (layout.captioned_image)
            with gr.Column(min_width=240):
                query_img = captioned_image("**Query**: click the building", "demo-query", h)
                with gr.Row():
                    up_query = gr.UploadButton("Upload query image", elem_id="demo-upload-query", size="sm")
                    up_mask = gr.UploadButton("Upload mask PNG", elem_id="demo-upload-mask", size="sm")
                mode = gr.Radio(list(PROMPTS), value="point", label="prompt (point: 1 click, box: 2 clicks, "
                                "mask: the example's or an uploaded one)", elem_id="demo-mode")
                with gr.Row():
                    box_text = gr.Textbox("", label="box x, y, w, h (query pixels)", elem_id="demo-box", scale=3)
                    box_btn = gr.Button("Use box", elem_id="demo-box-run", scale=1, size="sm")
                with gr.Row():
                    run_btn = gr.Button("Run", variant="primary", elem_id="demo-run")
                    all_btn = gr.Button("Run all three prompts", elem_id="demo-run-all")
                # under the buttons, so that an error (and every step's message) shows where the user acts
                status = gr.Markdown("Pick an example above, or upload a query image and a satellite tile.",
                                     elem_id="demo-status")
            with gr.Column(min_width=240):
                tile_img = captioned_image("**Answer**: box + score, mask, camera", "demo-tile", h)
                up_tile = gr.UploadButton("Upload satellite tile", elem_id="demo-upload-tile", size="sm")
            with gr.Column(min_width=240):
                truth_img = captioned_image("**Ground truth** (examples)", "demo-truth", h)
            with gr.Column(min_width=240):
                heat_img = captioned_image("**Camera position** heatmap", "demo-heatmap", h)
        with gr.Row():
            score = gr.Textbox("", label="objectness score", elem_id="demo-score", interactive=False)
            iou = gr.Textbox("", label="box IoU with the ground truth", elem_id="demo-iou", interactive=False)
            mask_iou = gr.Textbox("", label="mask IoU", elem_id="demo-mask-iou", interactive=False)
            camera = gr.Textbox("", label="camera position in the tile", elem_id="demo-camera", interactive=False)
            angles = gr.Textbox("", label="camera rotation", elem_id="demo-angles", interactive=False)
        timing = gr.Textbox("", label="prediction time", elem_id="demo-time", interactive=False)
        with gr.Accordion("All three prompts on the same encoder features", open=True):
            three = ThreeView(h)

        fields = {"score": score, "iou": iou, "mask_iou": mask_iou, "camera": camera, "angles": angles,
                  "time": timing}
        outputs = [state, status, model_info, ckpt, examples_info, gallery, query_img, tile_img, truth_img, heat_img,
                   mode, box_text, *three.components, *fields.values()]

        def session_of(s: DemoSession | None) -> DemoSession:
            return s if isinstance(s, DemoSession) else app.new_session()

        def pair_view(s: DemoSession, m: str, answer: Answer | None = None) -> dict:
            view = {query_img: render_query(s, h, m)[0], tile_img: render_tile(s, answer, h),
                    truth_img: render_truth(s, h), heat_img: render_heatmap(s, answer, h)}
            for key, value in answer_fields(answer, s.example is not None).items():
                view[fields[key]] = value
            return view

        def guard(fn: Callable[..., dict]) -> Callable[..., dict]:
            @functools.wraps(fn)  # keeps the signature: Gradio passes gr.SelectData by the type hint
            def run(*args: Any) -> dict:
                try:
                    return fn(*args)
                except DemoError as err:
                    return {status: f"**Error:** {app.page_text(str(err))}"}
                except Exception as err:  # noqa: BLE001 - never a stack trace in the page
                    log.exception("demo handler %s failed", fn.__name__)
                    return {status: f"**Error:** Something went wrong ({type(err).__name__}: {app.page_text(str(err))}); "
                                    "the details are in the terminal that runs the demo."}
            return run

        def answered(s: DemoSession, m: str, kind: str) -> dict:
            model = app.need_model()
            with app.lock:
                answer = predict(model, s, kind)
            view = pair_view(s, m, answer)
            r = answer.result
            iou_text = f", box IoU {r['box_iou']:.2f}" if r.get("box_iou") is not None else ""
            view[status] = (f"**Done:** {kind} prompt: score {r['score']:.2f}{iou_text} in {answer.seconds * 1000:.0f} ms "
                            f"on {model.device}, {model.precision}.")
            view[state] = s
            return view

        @guard
        def on_load_ckpt(path: str, s: DemoSession | None) -> dict:
            app.load_from_page(path)
            failed = app.model is None or app.model_message.startswith("**Error:**")
            return {model_info: app.model_message, examples_info: app.examples_message,
                    gallery: app.thumbnails, state: session_of(s),
                    status: "**Error:** The checkpoint could not be loaded: see the message above." if failed
                    else "Checkpoint loaded: pick an example or upload images."}

        @guard
        def on_example(s: DemoSession | None, m: str, evt: gr.SelectData) -> dict:
            s = session_of(s)
            if not app.examples:
                raise DemoError(app.examples_message or "No examples loaded.")
            example = app.examples[int(evt.index)]
            s.use_example(example)
            view = pair_view(s, m)
            view[state] = s
            view[box_text] = ""
            view.update(three.cleared())
            view[status] = (f"Loaded example {example.label}. Click the building on the query "
                            f"(ground truth in green on the right).")
            return view

        @guard
        def on_click(s: DemoSession | None, m: str, evt: gr.SelectData) -> dict:
            s = session_of(s)
            f = render_query(s, h, m)[1] if s.query_rgb is not None else 1.0
            x, y = (float(v) / f for v in evt.index)
            kind = s.click(x, y, m)
            if kind is None:
                view = {query_img: render_query(s, h, m)[0], state: s,
                        status: f"Box: first corner at ({x:.0f}, {y:.0f}); now click the opposite corner."}
                return view
            view = answered(s, m, kind)
            if kind == "box" and s.box is not None:
                view[box_text] = ", ".join(f"{v:.0f}" for v in s.box)
            return view

        @guard
        def on_box(s: DemoSession | None, text: str) -> dict:
            s = session_of(s)
            s.set_box(text)
            view = answered(s, "box", "box")
            view[mode] = "box"
            return view

        @guard
        def on_run(s: DemoSession | None, m: str) -> dict:
            return answered(session_of(s), m, m)

        @guard
        def on_mode(s: DemoSession | None, m: str) -> dict:
            s = session_of(s)
            s.corner = None
            view = {query_img: render_query(s, h, m)[0], state: s}
            view[status] = {"point": "Point: click the building on the query.",
                            "box": "Box: click two opposite corners of the building, or type x, y, w, h.",
                            "mask": "Mask: press Run to use the example's mask (or upload a mask PNG)."}[m]
            return view

        @guard
        def on_all(s: DemoSession | None, m: str) -> dict:
            s = session_of(s)
            model = app.need_model()
            with app.lock:
                answers, seconds, encoded, missing = predict_all_prompts(model, s)
            has_truth = s.example is not None
            view = pair_view(s, m, answers[0] if m not in s.answers else s.answers[m])
            view.update(three.shown(answers, lambda a: render_tile(s, a, h), has_truth,
                                    three_table(answers, seconds, encoded, missing, has_truth)))
            view[state] = s
            view[status] = (f"**Done:** {len(answers)} prompts in {seconds * 1000:.0f} ms; encoder ran on {encoded} "
                            "image(s).")
            return view

        @guard
        def on_upload_query(s: DemoSession | None, m: str, file: Any) -> dict:
            s = session_of(s)
            s.upload_query(upload_path(file))
            view = pair_view(s, m)
            view[state], view[box_text] = s, ""
            view.update(three.cleared())
            h0, w0 = s.query_rgb.shape[:2]  # type: ignore[union-attr]
            view[status] = (f"Query loaded ({w0}×{h0} px). " + ("Now click the building." if s.reference
                            else "Now upload the satellite tile."))
            return view

        @guard
        def on_upload_tile(s: DemoSession | None, m: str, file: Any) -> dict:
            s = session_of(s)
            s.upload_reference(upload_path(file))
            view = pair_view(s, m)
            view[state] = s
            view.update(three.cleared())
            h0, w0 = s.reference_rgb.shape[:2]  # type: ignore[union-attr]
            view[status] = (f"Satellite tile loaded ({w0}×{h0} px). " + ("Now click the building on the query."
                            if s.query else "Now upload the query image."))
            return view

        @guard
        def on_upload_mask(s: DemoSession | None, file: Any) -> dict:
            s = session_of(s)
            s.upload_mask(upload_path(file))
            return {state: s, mode: "mask", query_img: render_query(s, h, "mask")[0],
                    status: "Mask prompt loaded: press Run (mask mode) or Run all three prompts."}

        load_btn.click(on_load_ckpt, [ckpt, state], outputs)  # its message shows above, next to the button
        for event in (gallery.select(on_example, [state, mode], outputs),
                      query_img.select(on_click, [state, mode], outputs),
                      box_btn.click(on_box, [state, box_text], outputs),
                      box_text.submit(on_box, [state, box_text], outputs),
                      run_btn.click(on_run, [state, mode], outputs),
                      all_btn.click(on_all, [state, mode], outputs),
                      mode.input(on_mode, [state, mode], outputs),
                      up_query.upload(on_upload_query, [state, mode, up_query], outputs),
                      up_tile.upload(on_upload_tile, [state, mode, up_tile], outputs),
                      up_mask.upload(on_upload_mask, [state, up_mask], outputs)):
            event.then(None, [status], None, js=SHOW_ERROR_JS)  # an error off screen is scrolled into view
    return blocks


def _theme():
    """Gradio's default look with the system fonts (no web fonts: the page works offline)."""
    return gr.themes.Default(font=[gr.themes.Font("system-ui"), "sans-serif"],
                             font_mono=[gr.themes.Font("monospace"), "monospace"])


def launch(app: DemoApp, host: str = "127.0.0.1", port: int | None = None, block: bool = True,
           inbrowser: bool = False, quiet: bool = False):
    """Serve the page on ``host``:``port`` (0 / None: a free port). Returns (blocks, url); with ``block``
    it serves until interrupted."""
    blocks = build_app(app)
    port = int(port) if port else free_port(host)
    blocks.queue(default_concurrency_limit=1)
    started = time.perf_counter()
    _, url, _ = blocks.launch(server_name=host, server_port=port, prevent_thread_lock=True, inbrowser=inbrowser,
                              quiet=True, show_error=False, ssr_mode=False, share=False,
                              footer_links=[], theme=_theme())
    if not quiet:
        print(f"GAGeo demo on {url} (started in {time.perf_counter() - started:.1f} s); Ctrl+C stops it")
    if block:
        try:
            blocks.block_thread()
        finally:
            blocks.close()
    return blocks, url
