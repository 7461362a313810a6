"""What the dataset generators share (tools/metaworld, tools/egohand): the
shard format (`shards`) and the command-line driver that plans, writes,
resumes and indexes a dataset (`driver`). Each generator brings its own
simulator, tasks and per-episode labels."""
