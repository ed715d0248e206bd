"""The application layer: the ``kittiodom`` command line, its sub-commands, the evaluate job
and the demo. It may import every other layer; nothing below imports it."""
