"""Declarative data shipped as ``shapenetcoco.manifests``: categories.json and variants/*.json
(read with importlib.resources by ``shapenetcoco.sources.catalog``)."""
