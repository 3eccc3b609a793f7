"""Manual mode: after the last automatic recovery attempt, a person decides what happens next.

On a terminal the operator picks continue / reboot / home / quit within a timeout (no answer
means quit). Without a terminal (a batch job, CI) there is nobody to ask: the backend raises
RigUnavailableError and training saves its checkpoint and stops cleanly.
"""

from __future__ import annotations

import select
import sys
from collections.abc import Iterable
from typing import Protocol, TextIO

CHOICES = ("continue", "reboot", "home", "quit")


class Operator(Protocol):
    def available(self) -> bool:
        """Is there someone to ask?"""

    def choose(self, summary: str, timeout_s: float) -> str | None:
        """One of CHOICES, or None when nobody answered in time."""


def parse_choice(text: str) -> str | None:
    t = text.strip().lower()
    for choice in CHOICES:
        if t and choice.startswith(t):
            return choice
    return None


class TerminalOperator:
    """Ask on the controlling terminal (stdin must be a TTY)."""

    def __init__(self, stdin: TextIO | None = None, stdout: TextIO | None = None) -> None:
        self.stdin = stdin or sys.stdin
        self.stdout = stdout or sys.stderr

    def available(self) -> bool:
        try:
            return self.stdin.isatty()
        except (AttributeError, ValueError):
            return False

    def choose(self, summary: str, timeout_s: float) -> str | None:
        print(f"\n*** the rig needs you: {summary}", file=self.stdout)
        while True:
            print(
                f"[c]ontinue (fixed by hand), [r]eboot the servos, [h]ome, [q]uit "
                f"(quits by itself in {timeout_s:.0f} s): ",
                end="",
                file=self.stdout,
                flush=True,
            )
            ready, _, _ = select.select([self.stdin], [], [], timeout_s)
            if not ready:
                print("\nno answer: quitting", file=self.stdout)
                return None
            line = self.stdin.readline()
            if not line:
                return None
            choice = parse_choice(line)
            if choice is not None:
                return choice
            print(f"{line.strip()!r} is not one of {', '.join(CHOICES)}", file=self.stdout)


class ScriptedOperator:
    """Answers from a list (tests, scripted lab procedures); None once the list is used up."""

    def __init__(self, answers: Iterable[str | None]) -> None:
        self.answers = list(answers)
        self.asked: list[str] = []

    def available(self) -> bool:
        return True

    def choose(self, summary: str, timeout_s: float) -> str | None:
        self.asked.append(summary)
        return self.answers.pop(0) if self.answers else None


class NoOperator:
    """Nobody there (the default without a TTY)."""

    def available(self) -> bool:
        return False

    def choose(self, summary: str, timeout_s: float) -> str | None:
        return None
