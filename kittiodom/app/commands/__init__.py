"""One module per ``kittiodom`` sub-command (see :mod:`kittiodom.app.cli`)."""
