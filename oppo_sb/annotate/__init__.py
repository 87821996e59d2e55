"""Human labelling in a browser: ``oppo-sb annotate`` (store, render, server)."""
