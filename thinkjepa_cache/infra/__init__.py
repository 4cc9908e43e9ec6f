"""Shared infrastructure, the bottom layer both stages import (docs/architecture.md): errors and the CLI
error boundary, atomic JSON, leases, devices, progress, TOML checks, the cluster options and the
version. Nothing here imports anything else of thinkjepa."""
