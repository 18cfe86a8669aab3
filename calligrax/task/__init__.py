"""The task: KanjiVG glyphs, the scripted expert calligrapher, and the scores of written characters."""
