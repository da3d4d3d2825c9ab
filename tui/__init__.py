"""teop's operator console (Textual): ``teop tui [SITE.toml]`` or ``--connect`` to a site."""

from .app import TeopApp

__all__ = ["TeopApp"]
