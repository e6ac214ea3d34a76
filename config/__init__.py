"""The shipped data files: configs, URDFs, the DBC and the scenarios.

This directory stays at the top of the repository (the client's layout); the wheel installs it
as the package ``rtdaemon_config`` (``package-dir`` in ``pyproject.toml``) so that code finds the
files with ``importlib.resources.files("rtdaemon_config")`` in a checkout, an editable install
and a wheel alike. No code lives here.
"""
