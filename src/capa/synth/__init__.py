"""Seeded synthetic worlds: keyword streams and videos for tests, benchmarks and first runs."""
