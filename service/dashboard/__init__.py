"""The dashboard's data and rendering, kept apart from HTTP (service/api/dashboard.py):

- `queries`, `library`, `jobs`: one read transaction per view, column-only SELECTs, returning the
  pydantic models of `schemas` (what `GET /dashboard/api/...` returns).
- `svg`, `charts_usage`, `charts_time`, `charts_library`: dependency-free SVG built on the server.
- `pages`: the HTML page and one fragment per view (service/templates, service/static).
"""
