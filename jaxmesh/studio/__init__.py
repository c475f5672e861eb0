"""jaxmesh studio: a local web page to look at, deform and correct a fit (``jaxmesh studio``).

The paper's case for medial spring-mass models is intuitive, controlled
deformation (Hamarneh & McInerney 2003, sec. 3): drag a node with a mouse
spring (sec. 3.1, Fig. 3), bulge, stretch, bend or taper a region (sec. 3.2),
move along the statistically feasible modes (sec. 3.4). The studio puts that
on a page, with a fit from the current shape, live measures, undo and redo,
and export (corrections beside the original, never over it).

Layers, top down (each imports only from those below it, and jaxmesh only as
``import jaxmesh as jm`` at call time, plus ``jaxmesh.io``, ``jaxmesh.viz``,
``jaxmesh.data``):

- :mod:`~jaxmesh.studio.command`: the ``jaxmesh studio`` command line (parser,
  checks, the server's life);
- :mod:`~jaxmesh.studio.server`: starlette routes and the websocket;
- :mod:`~jaxmesh.studio.export`: the files of a result or a correction;
- :mod:`~jaxmesh.studio.session`: one open document, its history, and every
  edit as JAX dynamics (the physics choice is documented there: the server runs
  ``jm.simulate``, the page only draws);
- :mod:`~jaxmesh.studio.modes`, :mod:`~jaxmesh.studio.anchor`,
  :mod:`~jaxmesh.studio.measures`: mode sliders and feasibility, the drag's
  anchor force, the live measures;
- :mod:`~jaxmesh.studio.sources`: what can be opened (image, result folder,
  cohort folder);
- ``static/``: the page (plain JavaScript and SVG, no build step).

The server parts need the ``studio`` extra: ``pip install 'jaxmesh[studio]'``.
"""
