"""Pictures of the answers: the annotated overlay and the opening animation."""
