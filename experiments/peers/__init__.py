"""The peer benchmark's parts (experiments/bench_peers.py): its two setups and its report."""
