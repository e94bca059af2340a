"""The MuJoCo twin service (python -m services.sim) and its lock-step client (client.RemoteEnv)."""
