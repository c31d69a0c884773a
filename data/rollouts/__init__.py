"""Rollouts files: the HDF5 layout (:mod:`.format`), its one reader (:mod:`.read`), its writer (:mod:`.write`) and the
merge of shards (:mod:`.merge`). Labelling a file is :mod:`safefilter.data.label_file`."""
