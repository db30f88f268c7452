"""Interactive demo page: ``python src/demo.py ckpt_path=outputs/train/runs/<timestamp>`` (needs the ``demo``
extra: ``pip install -e ".[demo]"``).

Serves a local Gradio page on 127.0.0.1 (``port=0``: a free port): pick a SynthCity example or upload a query
and a satellite tile, click the building, see the box, mask, score, camera and heatmap (see ``conf/demo.yaml``).
Without ``ckpt_path`` it says how to get one and the page accepts a path. The Hydra entry is
``gageo.demo.cli.main``.
"""

from __future__ import annotations

from gageo.demo.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
