"""Pure numerics of ecoleaf: arrays and dataclasses in, dataclasses out.

Nothing here imports fastapi, sqlalchemy, pydantic, plotly or any other part of ``app``;
``tests/engine/test_purity.py`` enforces it.
"""
