"""The command lines, as functions an installed package exposes (``gageo-train``, ``gageo-eval``,
``gageo-predict``, ``gageo-report``, ``gageo-synthcity``, ``gageo-export``; see ``[project.scripts]``).

Each Hydra entry (``train``, ``eval``, ``predict``) is its own module so that Hydra names the job after it
(``train.log`` in the run folder) and finds the configs inside the package (``gageo/conf``), from any
folder and from a non-editable install. ``src/train.py`` and friends are thin wrappers around these.
"""
