"""The browser console: a phone or laptop camera streams to the teleoperation loop, the operator view is a web page.

``manyhands serve`` (:mod:`manyhands.cli.serve`) runs :class:`~manyhands.web.server.WebConsole`:
an aiohttp server with a camera page and an operator page, feeding
:class:`~manyhands.web.source.BrowserCameraSource` into the one
:class:`~manyhands.teleop.session.TeleopSession` loop. Protocol: :mod:`manyhands.web.protocol`.
"""
