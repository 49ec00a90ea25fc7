"""``python -m flowmotion``: the ``flowmotion`` command."""

from flowmotion_cli.launch import entry

entry()
