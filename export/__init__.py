"""markerdepth.export (installed under the markerdepth import name)."""
