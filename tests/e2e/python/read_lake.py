"""Reads an lts lake with the official `deltalake` package (and DuckDB over the data files).

usage: read_lake.py LAKE SITE SESSION [VERSION]
prints JSON: the session's points as read through Delta (at VERSION or the latest), the
sessions-table row, and the same points read by DuckDB straight from the Parquet files that
version references.
"""
import json
import sys

from deltalake import DeltaTable

lake, site, session = sys.argv[1:4]
version = int(sys.argv[4]) if len(sys.argv) > 4 else None

points = DeltaTable(f"{lake}/points", version=version)
part = [("site", "=", site), ("session", "=", session)]
t = points.to_pyarrow_table(partitions=part, columns=["x", "y", "z", "scan", "site", "session"])
out = {
    "version": points.version(),
    "count": t.num_rows,
    "x": t.column("x").to_pylist(),
    "y": t.column("y").to_pylist(),
    "z": t.column("z").to_pylist(),
    "scan": t.column("scan").to_pylist(),
    "sites": sorted(set(t.column("site").to_pylist())),
}
sessions = DeltaTable(f"{lake}/sessions").to_pyarrow_table(partitions=[("site", "=", site)])
rows = [r for r in sessions.to_pylist() if r["session"] == session]
out["catalog"] = [
    {k: (v.isoformat() if hasattr(v, "isoformat") else v) for k, v in r.items()} for r in rows
]
try:
    import duckdb

    files = [u for u in points.file_uris(partition_filters=part)]
    files = [f[len("file://"):] if f.startswith("file://") else f for f in files]
    if files:
        con = duckdb.connect()
        n, = con.execute(
            "SELECT count(*) FROM read_parquet($files)", {"files": files}
        ).fetchone()
        out["duckdb_count"] = n
except ImportError:
    pass
print(json.dumps(out))
