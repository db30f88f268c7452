"""Small helpers shared by the engine, the entry points and the tests: rank-aware logging
(``logging``), instantiation of callback / logger nodes (``instantiate``), rich printing of the config
(``rich_utils``), composing the Hydra configs from Python (``config``) and the tiny SynthCity set used
by tests and quick checks (``testing``)."""
