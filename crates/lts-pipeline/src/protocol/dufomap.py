# DUFOMap (Duberg et al., RA-L 2024; `pip install dufomap`) on the scans lts wrote: every
# session's scans integrated in time order with their sensor poses, free space propagated once,
# then each session's labelled points classified (1 dynamic: some ray saw the place free).
# Arguments: the folder lts wrote (scans.json, points.f32, queries), the output folder.
import json
import sys
import time

import numpy as np
import dufomap as dufomap_pkg
from dufomap import dufomap

src, out = sys.argv[1], sys.argv[2]
with open(f"{src}/scans.json") as f:
    meta = json.load(f)
points = np.fromfile(f"{src}/points.f32", dtype="<f4").reshape(-1, 3)
mapper = dufomap(
    meta["resolution"],
    meta["d_s"],
    meta["d_p"],
    num_threads=meta["threads"],
    hit_extension=True,
    ray_passthrough_hits=False,
)
start = time.time()
for s in meta["scans"]:
    cloud = points[s["offset"] : s["offset"] + s["count"]]
    pose = np.array(s["pose"], dtype=np.float64).reshape(4, 4)
    mapper.run(cloud, pose, cloud_transform=False)
mapper.oncePropagateCluster(if_propagate=True, if_cluster=False)
for q in meta["queries"]:
    xyz = np.fromfile(f"{src}/{q['file']}", dtype="<f4").reshape(-1, 3)
    labels = mapper.segment(xyz, np.eye(4), cloud_transform=False)
    np.asarray(labels, dtype=np.uint8).tofile(f"{out}/{q['session']}.u8")
print(json.dumps({"seconds": time.time() - start, "version": dufomap_pkg.__version__}))
