"""markerdepth.models (installed under the markerdepth import name)."""
