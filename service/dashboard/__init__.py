"""The dashboard's data and rendering, kept apart from HTTP (service/api/dashboard.py):

- `queries`, `library`, `jobs`: one read transaction per view, column-only SELECTs, returning the
  pydantic models of `schemas` (what `GET /dashboard/api/...` returns).
- `pages`: the HTML page and one fragment per view (service/templates); its charts are containers
  that service/static/dashboard.js fills with Vega-Lite (specs in service/static/charts*.js) from the
  same JSON.
"""
