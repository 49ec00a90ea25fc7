"""Typer front end of flowmotion (installed as the ``flowmotion`` command)."""
