"""The console's settings: built once (flags over environment over defaults), passed to the app."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.teacher_console.state import QueuePolicy


class ConsoleSettings(BaseSettings):
    """How the teacher console behaves. Each field can be set as AMPS_CONSOLE_<FIELD>."""

    model_config = SettingsConfigDict(
        env_prefix="AMPS_CONSOLE_", use_attribute_docstrings=True, extra="ignore"
    )

    study: str = "demo"
    """The study to join (its id is part of every key)."""
    teacher: str = "teacher"
    """The teacher's name on the bus: robots address this name, labels carry it."""
    order: QueuePolicy = "arrival"
    """Queue order: arrival, confidence (least confident first) or waiting (longest waiting
    robot first, counting its earlier requests)."""
    auto_next: bool = False
    """Take the next request by itself when the teacher is present and free."""
    start_away: bool = False
    """Start away rather than present."""
    watch: str | None = None
    """Robot to watch from the start (AMPS condition); none by default."""
    status_period_s: float = Field(default=2.0, gt=0.0)
    """Seconds between two TeacherStatus messages when nothing changes."""
    expiry_grace_s: float = Field(default=1.0, ge=0.0)
    """A pending request is shown as expired this long after the robot's wait ran out, if the
    robot's own release has not come."""
    expired_keep: int = Field(default=8, ge=0)
    """Expired requests listed under the queue."""
    returns_keep: int = Field(default=30, ge=1)
    """Episode returns in each robot's sparkline."""
    render_timeout_s: float = Field(default=2.0, gt=0.0)
    """How long to wait for the simulator's drawing of a state."""
    bus_check_period_s: float = Field(default=0.5, gt=0.0)
    """Seconds between two checks that the bus is reachable."""
    distractor: bool = True
    """Show the distractor task (arithmetic problems) and record its answers."""
    distractor_seed: int = 0
    """Seed of the distractor problems, so every teacher of a study gets the same ones."""
    distractor_max_operand: int = Field(default=99, ge=2)
    """Largest operand of an addition or subtraction problem."""
