"""The model folder a tool uses: the one given, else the checkout's default, else a clear error
(a non-editable install has no default; matmap.service.config)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from matmap.service.config import DEFAULT_MODEL_DIR, MODEL_DIR_HELP


def model_dir_or_default(model_dir: Optional[Path | str]) -> Path:
    chosen = model_dir or DEFAULT_MODEL_DIR
    if chosen is None:
        from matmap.service.cli_errors import MODEL, CliError
        raise CliError(f"no model folder: {MODEL_DIR_HELP}", MODEL)
    return Path(chosen)
