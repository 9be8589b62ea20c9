"""The one exception type that reaches the user as a single clear line."""

from __future__ import annotations


class FarsightError(Exception):
    """A problem with the user's input or environment; the CLI prints it as one line and exits 2."""

    settings: tuple[str, ...] = ()
    """config settings the message names by their field names (e.g. "max_frames"): the CLI shows
    each as the option that sets it (--max-frames), a recipe's reader sees its own key"""

    @classmethod
    def about(cls, settings: str | tuple[str, ...], message: str) -> FarsightError:
        """An error about the named setting(s), which `message` names as written in a config."""
        err = cls(message)
        err.settings = (settings,) if isinstance(settings, str) else tuple(settings)
        return err
