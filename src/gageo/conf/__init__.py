"""The Hydra configs (a package so that Hydra finds them as ``pkg://gageo.conf`` from an installed gageo)."""
