"""A local web page (Gradio, the optional ``demo`` extra) to try a checkpoint interactively: pick an example
of the SynthCity test / unseen splits or upload a query and a satellite tile, click the building, and see the
answer drawn on the tile. ``python src/demo.py ckpt_path=...`` starts it (``gageo.demo.cli.run_demo``).

* ``model``: checkpoint loading, device / precision, the no-checkpoint message;
* ``examples``: the gallery, read through ``gageo.data.cmaloc.CMALocDataset``;
* ``session``: one visitor's pair and prompt, uploads, predictions and drawings (no Gradio);
* ``messages``: the text of an answer (fields, the three-prompt table);
* ``app``: the Gradio page and its server.
"""

from gageo.demo.model import DemoError, DemoModel, load_model, no_checkpoint_message

__all__ = ["DemoError", "DemoModel", "load_model", "no_checkpoint_message"]
