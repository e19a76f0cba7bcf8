"""``jointflow clinic``: every subject's sessions in one place (docs/clinic.md).

``cli`` the command, ``db`` the SQLite database (schema and migrations),
``indexer`` the recordings into the index, ``app`` the web application
(Starlette on uvicorn), ``live`` the bus sink of the live page, ``trend`` the
range-of-motion plots. Only ``cli`` is imported by ``jointflow --help``; the
web framework is imported when ``serve`` runs.
"""
