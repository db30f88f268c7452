"""Small helpers shared by the engine, the entry points and inference: rank-aware logging (``logging``),
instantiation of callback / logger nodes (``instantiate``), rich printing of the config (``rich_utils``)
and inference precision (``precision``). They import nothing else of gageo; the config module is
``gageo.config`` and the tests' helpers live in ``tests/helpers``."""
