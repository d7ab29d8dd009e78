"""mmaud-pipe library: decoding, alignment, clustering, shards, models, metrics.

Pure functions over arrays and typed params. Nothing here reads params.yaml, argv or a
hard-coded data path; the file-system boundary is `stages`.
"""
