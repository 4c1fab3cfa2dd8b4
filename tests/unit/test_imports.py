import subprocess
import sys

from uaq_monitor.errors import DependencyNotInstalled, UAQError, require


def test_serving_side_modules_import_no_torch():
    code = (
        "import sys, uaq_monitor, uaq_monitor.runtime.metrics, uaq_monitor.envs.ood_states, "
        "uaq_monitor.errors, uaq_monitor.cli\n"
        "bad = [m for m in ('torch', 'gymnasium') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_service_and_wrappers_import_no_torch():
    import pytest

    pytest.importorskip("fastapi")
    pytest.importorskip("gymnasium")
    code = (
        "import sys, uaq_monitor.serve, uaq_monitor.artifact, uaq_monitor.runtime.guard\n"
        "assert 'torch' not in sys.modules and 'gymnasium' not in sys.modules\n"
        "import uaq_monitor.wrappers\n"
        "assert 'torch' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_extra_names_the_pip_extra():
    try:
        require("surely_not_a_module_xyz", "train")
    except DependencyNotInstalled as exc:
        assert isinstance(exc, UAQError) and isinstance(exc, ImportError)
        assert "uaq-monitor[train]" in str(exc)
    else:  # pragma: no cover
        raise AssertionError("require() did not raise")


def test_train_does_not_reach_up_into_evaluation():
    import ast
    from pathlib import Path

    import uaq_monitor

    train_dir = Path(uaq_monitor.__file__).parent / "train"
    for path in sorted(train_dir.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                assert not node.module.startswith("uaq_monitor.evaluation"), (
                    path.name,
                    node.module,
                )
