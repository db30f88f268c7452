"""Area search on a georeferenced orthophoto: ``python src/search.py ckpt_path=CKPT query=Q area=ORTHO.tif
prompt.point=[x,y]``.

Also ``prompt.box=[x,y,w,h]`` / ``prompt.mask=PNG``, ``prior.x/y`` (or ``prior.lon/lat``) with
``prior.radius_m``, ``queries=list.json|csv`` for many queries, and ``+experiment=search_eval`` for the
SynthCity evaluation (see ``conf/search.yaml``, ``docs/search.md``). Installed: ``gageo-search``
(``gageo.cli.search``).
"""

from __future__ import annotations

from gageo.cli.search import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
