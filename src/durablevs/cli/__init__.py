from durablevs.cli.main import main

__all__ = ["main"]
