"""``python src/demo.py ckpt_path=...`` (and ``gageo-demo`` once ``[project.scripts]`` lists
``gageo.demo.cli:main``): Hydra around ``run_demo``, with the configs found inside the package (``gageo/conf``).

``run_demo(cfg)`` loads the checkpoint (a missing or wrong one is reported, on the command line and on the
page, with how to get one), reads the gallery examples and serves the page on ``cfg.host``:``cfg.port``. A
problem before the page starts (Gradio missing, port taken) ends with a one-line error and status 2.
"""

from __future__ import annotations

import sys
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from gageo.config import register_resolvers
from gageo.demo.model import DemoError, no_checkpoint_message

__all__ = ["main", "run_demo", "settings_from_config"]

register_resolvers()  # before Hydra resolves the run folder (conf/hydra/default.yaml)


def _plain(value: Any) -> Any:
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def settings_from_config(cfg: DictConfig):
    from gageo.demo.app import DemoSettings

    ckpt = None if OmegaConf.is_missing(cfg, "ckpt_path") else cfg.get("ckpt_path")
    return DemoSettings(
        ckpt_path=str(ckpt) if ckpt not in (None, "") else None, net=dict(_plain(cfg.get("net")) or {}),
        allow_pickle=bool(cfg.get("allow_pickle", False)), device=str(cfg.get("device", "auto")),
        data_root=str(cfg.data_root) if cfg.get("data_root") else None,
        splits=tuple(_plain(cfg.get("splits")) or ("test", "unseen_test")),
        examples_per_split=int(cfg.get("examples_per_split", 6)), display_height=int(cfg.get("display_height", 320)),
        thumbnail_height=int(cfg.get("thumbnail_height", 96)), cache_size=int(cfg.get("cache_size", 64)),
        log_dir=str(cfg.paths.log_dir) if cfg.get("paths") and cfg.paths.get("log_dir") else None,
        files_dir=str(cfg.files_dir) if cfg.get("files_dir") else None,
    )


def run_demo(cfg: DictConfig, block: bool = True):
    """Serve the demo page; returns (app, blocks, url) (after the server stops, with ``block``)."""
    from gageo.demo.app import DemoApp, gradio_missing_message, launch

    missing = gradio_missing_message()
    if missing:
        raise DemoError(missing)
    settings = settings_from_config(cfg)
    if settings.ckpt_path is None:
        print(no_checkpoint_message(settings.log_dir).replace("**", ""))
        print("\nThe page starts anyway: type a checkpoint path there (one under files_dir, default the examples "
              "folder; the page reads no other server files).")
    app = DemoApp(settings)
    if settings.ckpt_path is not None:
        print(app.model_message.replace("**", ""))
        if app.model is not None:
            print(app.examples_message.replace("**", ""))
    blocks, url = launch(app, str(cfg.get("host", "127.0.0.1")), cfg.get("port"), block=block,
                         inbrowser=bool(cfg.get("inbrowser", False)))
    return app, blocks, url


@hydra.main(version_base="1.3", config_path="../conf", config_name="demo")
def main(cfg: DictConfig) -> None:
    try:
        run_demo(cfg)
    except DemoError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except OSError as err:  # e.g. the port is taken
        print(f"error: cannot serve the demo on {cfg.host}:{cfg.port}: {err} (port=0 picks a free port)",
              file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        pass
