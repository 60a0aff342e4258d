"""markerdepth.training (installed under the markerdepth import name)."""
