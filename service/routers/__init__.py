"""The HTTP routes, one module per concern: the page, docs and health (``page``), the volumes
(``volumes``) and their rendered views (``views``)."""
