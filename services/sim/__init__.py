"""The MuJoCo twin service (python -m services.sim); its lock-step client is twin.remote.RemoteEnv."""
