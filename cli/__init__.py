"""The ``oppo-sb`` command line."""
