"""What stages draw and write for people to read: score's Markdown tables (score_markdown) and
the PNG plots of train, score and predict (plots). No stage of its own: the stages call them."""
