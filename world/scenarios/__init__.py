"""Built-in scenarios, loadable by name (``zflock run paper-flocking``)."""
