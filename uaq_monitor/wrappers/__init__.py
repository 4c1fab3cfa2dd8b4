"""gymnasium wrappers around a deployed, guarded policy (needs gymnasium; imports no torch)."""

from uaq_monitor.wrappers.guarded import GuardedEnv, GuardedPolicy, GuardedVectorEnv

__all__ = ["GuardedEnv", "GuardedPolicy", "GuardedVectorEnv"]
