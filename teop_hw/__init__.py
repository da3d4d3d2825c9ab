"""teop-hw: ordering multi-robot task executions with mobile agents over Eclipse Zenoh."""

__version__ = "0.1.0"
