"""Errors of osrl_arena. Every one says what was expected, what came, and how to fix it."""

from __future__ import annotations


class ArenaError(ValueError):
    """Base of the errors a user can cause (bad input, bad config, bad artifact).

    The CLI prints these as one line and exits with code 2.
    """


class ArenaActionError(ArenaError):
    """An agent's action was malformed (NaN, wrong shape); the message names the agent."""


class ArtifactError(ArenaError):
    """A policy or model artifact is missing, tampered with, truncated, or for another task."""


class ConfigError(ArenaError):
    """A tournament or shield configuration is malformed; the message names the field."""
