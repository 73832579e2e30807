"""The studio's GUI panels, one module per folder of the side bar. Each defines a panel class
built with the view (:class:`studio.ui.server.Studio`): it adds its handles to
``view.server.gui``, wires their callbacks to the runner's methods, and may refresh what it
shows from the ui thread (``refresh`` at the GUI rate, ``refresh_slow`` at the plot rate)."""
