"""`[replay]`: the replay buffer's tables, and everything `dslp-replay` reads from config.toml."""

from __future__ import annotations

from pydantic import Field

from core.config import BusConfig, Section


class ReplayConfig(Section):
    """`[replay]`: the replay buffer: its LMDB store, capacity and eviction, and the agent's spool."""

    path: str = ""
    capacity_samples: int = Field(50_000, ge=1)
    capacity_gib: float = Field(64.0, gt=0)
    recent_share: float = Field(0.2, ge=0, lt=1)
    region_floor_samples: int = Field(32, ge=0)
    reservoir: bool = True  # false: FIFO, only the newest samples stay (the continual-learning ablation)
    batch_samples: int = Field(32, ge=1)
    initial_map_mib: int = Field(1024, ge=1)
    min_free_disk_mib: int = Field(1024, ge=0)
    max_message_mib: float = Field(8.0, gt=0)
    spool_path: str = ""
    spool_max_samples: int = Field(256, ge=1)
    resend_after_s: float = Field(5.0, gt=0)
    daemon_probe_s: float = Field(2.5, gt=0)  # how long the agent listens for a daemon before starting its own


class ReplaySettings(Section):
    """Everything `dslp-replay` reads from config.toml."""

    replay: ReplayConfig = ReplayConfig()
    bus: BusConfig = BusConfig()
