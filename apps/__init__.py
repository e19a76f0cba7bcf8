"""The applications on top of the runtime: what a user runs.

``demo``, ``process`` (offline estimation), ``replay``, ``recover``, ``report``,
``importers`` (public datasets to MCAP) and ``bench``. They may import
``pipeline`` (the runtime), ``operators`` and ``drivers``; nothing imports them
but the CLI's command table (``pipeline/cli.py``, by module name).
"""
