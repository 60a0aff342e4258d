"""markerdepth.data_gen (installed under the markerdepth import name)."""
