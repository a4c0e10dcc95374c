"""The language instructions of cachekit's own toy task, as data that both sides can import.

:mod:`cachekit.toy` records episodes with these instructions (task index ``i`` names the target
``COLOR_NAMES[i]``); the teachers' tiny and toy presets tokenize offline with a word-level
vocabulary (:data:`cachekit.teachers.prismatic.TINY_WORDS`) that must cover them. Neither imports
the other: both import this module. A changed word changes the presets' tokenizer, and with it
their config digests and the fingerprints of caches built with them.
"""

from __future__ import annotations

__all__ = ["COLOR_NAMES", "TASKS"]

#: Target colour names, in task-index order.
COLOR_NAMES: tuple[str, ...] = ("red", "green", "blue", "yellow")
#: The four language instructions; task index ``i`` names target ``COLOR_NAMES[i]``.
TASKS: tuple[str, ...] = tuple(f"move to the {name} target" for name in COLOR_NAMES)
