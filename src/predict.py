"""Predict on your own pairs: ``python src/predict.py ckpt_path=CKPT query=Q reference=R prompt.point=[x,y]``.

Also ``prompt.box=[x,y,w,h]`` / ``prompt.mask=PNG``, or ``pairs=list.json|csv`` for many pairs (see
``conf/predict.yaml``). Installed: ``gageo-predict`` (``gageo.cli.predict``).
"""

from __future__ import annotations

from gageo.cli.predict import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
