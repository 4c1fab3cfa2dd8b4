"""promtool on deploy/prometheus: the config and the rules are valid, the rule unit tests pass."""

import subprocess

from deploy_env import DEPLOY

PROM = DEPLOY / "prometheus"


def run(promtool, *args):
    r = subprocess.run([promtool, *args], cwd=PROM, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout


def test_config_and_rules_are_valid(promtool):
    out = run(promtool, "check", "config", "prometheus.yml")
    assert "2 rule files found" in out
    run(promtool, "check", "rules", *sorted(str(p) for p in (PROM / "rules").glob("*.yml")))


def test_rule_unit_tests_pass(promtool):
    assert "SUCCESS" in run(promtool, "test", "rules", "tests/uaq-rules.test.yml")
