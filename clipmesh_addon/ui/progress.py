"""How a run's progress reads: one line for the panel and the status bar."""

from __future__ import annotations


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    minutes, seconds = divmod(seconds, 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes}:{seconds:02d}"


def progress_text(status) -> str:
    """E.g. "120 / 300 · loss -0.312 · 1:05 left" (a session's ``Status``)."""
    if status.state == "starting":
        return "Starting the worker (loading the models)..."
    parts = [f"{status.iteration} / {status.iterations}"]
    if status.loss is not None:
        parts.append(f"loss {status.loss:.3f}")
    if status.eta_s is not None:
        parts.append(f"{_duration(status.eta_s)} left")
    return " · ".join(parts)
