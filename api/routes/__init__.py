"""The API's routers: tasks, joints, safety (e-stop), status (bus, health, metrics), telemetry."""
