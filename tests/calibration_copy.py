"""Copy a calibration as a user moves one: the JSON with the dynamics model it names."""

import shutil
from pathlib import Path

from uaq_monitor.runtime.calibration import calibration_files


def copy_calibration(src: Path, dest: Path) -> None:
    """``src`` (a calibration file) to the file ``dest``, its dynamics model beside it."""
    first, *rest = calibration_files(src)
    dest.write_text(first.read_text())
    for f in rest:
        shutil.copy(f, dest.parent / f.relative_to(first.parent))
