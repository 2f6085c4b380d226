"""The stage graph, the content-keyed cache and the Ray executor."""
