"""Pieces of the demo page's layout (Gradio): an image with its caption above it, never a label badge drawn over
the picture (issue 33: the tile's label hid a predicted camera near the top-left), the row of the three
prompts' answer tiles, and the script that brings an error into view next to the button that caused it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from gageo.demo.session import PROMPTS, Answer

__all__ = ["SHOW_ERROR_JS", "ThreeView", "captioned_image"]

# run after an event (``.then(None, [status], None, js=...)``): when the status line now holds an error, scroll
# it into view if it is not (``nearest``: the least scrolling, the button above it stays on screen). The status
# value comes as the argument (the page's store is already updated); the next frame has the new text laid out.
SHOW_ERROR_JS = """(status) => {
  if (String(status ?? '').includes('Error:')) {
    requestAnimationFrame(() => document.getElementById('demo-status')?.scrollIntoView({block: 'nearest'}));
  }
  return [];
}"""


def captioned_image(caption: str, elem_id: str, height: int):
    """A read-only image shown under a one-line Markdown caption (``<elem_id>-caption``): the image has no
    label of its own, so nothing is drawn over it (its buttons are off too)."""
    import gradio as gr

    gr.Markdown(caption, elem_id=f"{elem_id}-caption", elem_classes=["demo-caption"])
    return gr.Image(None, label=caption.replace("*", ""), show_label=False, elem_id=elem_id, type="numpy",
                    format="png", interactive=False, height=height, buttons=[])


class ThreeView:
    """The answers of the three prompts side by side: one captioned tile per prompt (``demo-three-<prompt>``,
    inside the row ``demo-three``) and the table under them."""

    def __init__(self, height: int) -> None:
        import gradio as gr

        self.captions: dict[str, Any] = {}
        self.images: dict[str, Any] = {}
        with gr.Row(elem_id="demo-three"):
            for kind in PROMPTS:
                with gr.Column(min_width=240):
                    self.captions[kind] = gr.Markdown(self.idle(kind), elem_id=f"demo-three-{kind}-caption",
                                                      elem_classes=["demo-caption"])
                    self.images[kind] = gr.Image(None, label=kind, show_label=False, elem_id=f"demo-three-{kind}",
                                                 type="numpy", format="png", interactive=False, height=height,
                                                 buttons=[])
        self.table = gr.Markdown("", elem_id="demo-three-table")

    @staticmethod
    def idle(kind: str) -> str:
        return f"**{kind}** prompt"

    @property
    def components(self) -> list[Any]:
        return [*self.captions.values(), *self.images.values(), self.table]

    def cleared(self) -> dict[Any, Any]:
        """The view with no answers (a new pair)."""
        view: dict[Any, Any] = {self.captions[k]: self.idle(k) for k in PROMPTS}
        view.update({self.images[k]: None for k in PROMPTS})
        view[self.table] = ""
        return view

    def shown(self, answers: Sequence[Answer], render: Callable[[Answer], np.ndarray | None], has_truth: bool,
              table: str) -> dict[Any, Any]:
        """The view with ``answers`` (``render`` draws one on the tile); a prompt not run says so."""
        view = self.cleared()
        for kind in PROMPTS:
            if kind not in {a.prompt_type for a in answers}:
                view[self.captions[kind]] = f"**{kind}**: not run (no prompt)"
        for a in answers:
            caption = f"**{a.prompt_type}**: score {a.score:.2f}"
            if has_truth and a.box_iou is not None:
                caption += f", IoU {a.box_iou:.2f}"
            view[self.captions[a.prompt_type]] = caption
            view[self.images[a.prompt_type]] = render(a)
        view[self.table] = table
        return view
