"""The terminal view of ``eha-hil monitor`` (textual; ``pip install 'eha-hil[monitor]'``).

Polls the bus every ``poll_s`` without blocking, feeds :class:`~eha_hil.monitor.model.MonitorModel`
and redraws: the state in colour, the lines of the model, scrolling traces of position and
command. ``r`` asks for confirmation, then sends one E2E-protected ``EHA_RESET_REQ``; ``q``
quits. Tested headless with textual's pilot (``App.run_test``).
"""

from __future__ import annotations

from collections.abc import Callable

from textual.app import App, ComposeResult
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Footer, Label, Sparkline, Static

from eha_hil.monitor.model import MonitorModel

# (text, background) of the state banner
STATE_COLOURS = {"RUNNING": ("white", "darkgreen"), "ARMING": ("black", "cyan"),
                 "WAIT_FEEDBACK": ("black", "yellow"), "FAULT": ("white", "red"),
                 "STOPPED": ("white", "dimgray"), "SILENT": ("white", "red"),
                 "NO_STATUS": ("black", "lightgray"), "START": ("black", "lightgray")}


class ConfirmReset(ModalScreen[bool]):
    """Reset only on an explicit yes: a reset re-arms the axis."""

    BINDINGS = [("y", "answer(True)", "yes"), ("n", "answer(False)", "no"),
                ("escape", "answer(False)", "no")]
    DEFAULT_CSS = """
    ConfirmReset { align: center middle; }
    #dialog { width: 60; height: auto; border: thick $error; padding: 1 2; background: $surface; }
    """

    def compose(self) -> ComposeResult:
        with Vertical(id="dialog"):
            yield Label("Send EHA_RESET_REQ? The gateway clears its latched fault, waits for "
                        "feedback and arms the axis again.")
            with Horizontal():
                yield Button("Reset (y)", variant="error", id="yes")
                yield Button("Cancel (n)", id="no")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.dismiss(event.button.id == "yes")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


class MonitorApp(App):
    TITLE = "eha-hil monitor"
    BINDINGS = [("r", "reset", "reset fault"), ("q", "quit", "quit")]
    DEFAULT_CSS = """
    #state { height: 3; content-align: center middle; text-style: bold; }
    Sparkline { height: 4; margin: 0 1; }
    .line { margin: 0 1; }
    """

    def __init__(self, model: MonitorModel, poll: Callable[[], None],
                 send_reset: Callable[[], None], where: str, poll_s: float = 0.05):
        super().__init__()
        self.model, self._poll, self._send_reset = model, poll, send_reset
        self.where, self.poll_s = where, poll_s
        self.resets_sent = 0

    def compose(self) -> ComposeResult:
        # Kept by reference: the view is refreshed while the confirmation screen is on top.
        self.banner = Static(id="state")
        self.lines = {name: Static(classes="line", id=name)
                      for name in ("gateway", "axis", "drive", "rates")}
        self.traces = {name: Sparkline([], id=name) for name in ("position", "command")}
        self.note = Static(classes="line", id="note")
        yield self.banner
        yield from self.lines.values()
        yield Label(" position [mm], last 10 s")
        yield self.traces["position"]
        yield Label(" speed command [rad/s], last 10 s")
        yield self.traces["command"]
        yield self.note
        yield Footer()

    def on_mount(self) -> None:
        self.sub_title = self.where
        self.set_interval(self.poll_s, self.refresh_view)
        self.refresh_view()

    def refresh_view(self) -> None:
        self._poll()
        m = self.model
        state = m.state()
        self.banner.update(state if state != "FAULT" else f"FAULT {m.fault()}")
        self.banner.styles.color, self.banner.styles.background = STATE_COLOURS.get(
            state, ("white", "black"))
        self.lines["gateway"].update(m.gateway_line())
        self.lines["axis"].update(m.axis_line())
        self.lines["drive"].update(m.drive_line())
        self.lines["rates"].update(m.rates_line())
        self.traces["position"].data = list(m.position_trace)
        self.traces["command"].data = list(m.command_trace)

    def action_reset(self) -> None:
        def answered(yes: bool | None) -> None:
            if yes:
                self._send_reset()
                self.resets_sent += 1
                self.note.update("reset requested (EHA_RESET_REQ sent)")
            else:
                self.note.update("reset cancelled")

        self.push_screen(ConfirmReset(), answered)

