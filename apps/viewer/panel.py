"""The Dear ImGui control panel: the descriptor, the view toggles and the live figures.

:class:`Panel` owns an ImGui context and its moderngl renderer; the window feeds it input events
(``panel.io``), headless runs feed none. Each widget's screen rectangle of the last frame is kept
in :attr:`Panel.rects` so tests (and scripts) can click the panel like a person would.
"""
from __future__ import annotations

import moderngl
from imgui_bundle import imgui

from .controls import KEY_HELP, ZONES, Controls
from .imgui_gl import ImGuiRenderer
from .stats import Figures

PANEL_WIDTH = 310
_SLIDER = PANEL_WIDTH - 110  # sliders' frames; their labels sit to the right
_WARN = imgui.ImVec4(1.0, 0.45, 0.3, 1.0)
_ACTIVE = imgui.ImVec4(0.85, 0.45, 0.15, 1.0)


class Panel:
    """Draws the control panel onto the framebuffer in use and applies its edits to ``Controls``."""

    def __init__(self, ctx: moderngl.Context, scale: float = 1.0):
        self.imgui = imgui.create_context()
        imgui.set_current_context(self.imgui)
        self.io = imgui.get_io()
        self.io.set_ini_filename("")  # no imgui.ini next to the user's files
        imgui.style_colors_dark()
        style = imgui.get_style()
        style.font_scale_main = scale
        style.window_rounding = 6.0
        style.set_color_(imgui.Col_.window_bg, imgui.ImVec4(0.08, 0.09, 0.11, 0.86))
        self.renderer = ImGuiRenderer(ctx)
        self.rects: dict[str, tuple[float, float, float, float]] = {}
        self.visible = True
        self.help = False

    @property
    def wants_mouse(self) -> bool:
        return self.visible and self.io.want_capture_mouse

    @property
    def wants_keyboard(self) -> bool:
        return self.visible and self.io.want_capture_keyboard

    def _keep(self, name: str, width: float | None = None) -> None:
        """Remember the last item's rectangle; ``width``: only its first ``width`` pixels (a
        slider's frame without its label)."""
        a, b = imgui.get_item_rect_min(), imgui.get_item_rect_max()
        self.rects[name] = (a.x, a.y, b.x if width is None else a.x + width, b.y)

    def frame(self, controls: Controls, figures: Figures, size: tuple[int, int], dt: float,
              fb_scale: float = 1.0) -> None:
        """One ImGui frame: read this frame's input, draw the panel, render it.

        size: the framebuffer in pixels; fb_scale: framebuffer pixels per window unit (2 on a
        HiDPI screen), since mouse events come in window units.
        """
        imgui.set_current_context(self.imgui)
        self.io.display_size = imgui.ImVec2(size[0] / fb_scale, size[1] / fb_scale)
        self.io.display_framebuffer_scale = imgui.ImVec2(fb_scale, fb_scale)
        self.io.delta_time = max(float(dt), 1e-4)
        imgui.new_frame()
        if self.visible:
            self._draw(controls, figures, size)
        imgui.render()
        self.renderer.render(imgui.get_draw_data())

    def _draw(self, c: Controls, fig: Figures, size) -> None:
        imgui.set_next_window_pos(imgui.ImVec2(8, 8), imgui.Cond_.always)
        imgui.set_next_window_size(imgui.ImVec2(PANEL_WIDTH, 0), imgui.Cond_.always)
        imgui.set_next_window_size_constraints(imgui.ImVec2(PANEL_WIDTH, 0),
                                               imgui.ImVec2(PANEL_WIDTH, size[1] - 16))
        flags = imgui.WindowFlags_.no_move | imgui.WindowFlags_.no_resize
        expanded, _ = imgui.begin("WalkNet", None, flags)
        self._keep("window")
        if expanded:
            self._descriptor(c)
            imgui.separator()
            self._toggles(c)
            imgui.separator()
            self._figures(fig)
            if self.help:
                imgui.separator()
                for k, v in KEY_HELP.items():
                    imgui.text_disabled(f"{k}: {v}")
        # The window's rectangle spans everything drawn in it.
        p, s = imgui.get_window_pos(), imgui.get_window_size()
        self.rects["window"] = (p.x, p.y, p.x + s.x, p.y + s.y)
        imgui.end()

    def _descriptor(self, c: Controls) -> None:
        d = c.descriptor
        imgui.push_item_width(_SLIDER)
        changed, v = imgui.slider_float("direction", d.direction, -1.0, 1.0, "%.2f")
        self._keep("direction", _SLIDER)
        if changed:
            c.update(direction=v)
        changed, v = imgui.slider_float("valence", c.descriptor.valence, 0.0, 4.0, "%.2f")
        self._keep("valence", _SLIDER)
        if changed:
            c.update(valence=v)
        changed, v = imgui.slider_float("arousal", c.descriptor.arousal, 0.0, 4.0, "%.2f")
        self._keep("arousal", _SLIDER)
        if changed:
            c.update(arousal=v)
        imgui.pop_item_width()

        imgui.text_disabled("affect: valence across, arousal up")
        current = c.zone()
        bw = (PANEL_WIDTH - 30) / 3
        for arousal in (3, 2, 1):
            for valence in (1, 2, 3):
                active = (valence, arousal) == current
                if active:
                    imgui.push_style_color(imgui.Col_.button, _ACTIVE)
                if imgui.button(f"{ZONES[(valence, arousal)]}##zone{valence}{arousal}",
                                imgui.ImVec2(bw, 22)):
                    c.set_zone(valence, arousal)
                self._keep(f"zone {valence} {arousal}")
                if active:
                    imgui.pop_style_color()
                if valence < 3:
                    imgui.same_line()

        imgui.text_disabled("signature (weights sum to 1)")
        imgui.push_item_width(_SLIDER)
        for name in c.table.signatures:
            changed, v = imgui.slider_float(f"{name}##sig", c.weight("signature", name), 0.0, 1.0,
                                            "%.2f")
            self._keep(f"signature {name}", _SLIDER)
            if changed:
                c.set_signature(name, v)
        imgui.pop_item_width()
        for i, name in enumerate(c.table.functions):
            if imgui.radio_button(name, c.weight("function", name) > 0.5):
                c.set_function(name, 1.0)
            self._keep(f"function {name}")
            imgui.same_line()
        imgui.new_line()

    def _toggles(self, c: Controls) -> None:
        toggles = (("physics", "physics"), ("assist", "assist"), ("balance", "balance"),
                   ("ghost", "ghost"), ("trail", "trail"), ("paused", "pause"),
                   ("follow_path", "follow path"), ("foot_lock", "foot lock (F)"))
        for i, (name, label) in enumerate(toggles):
            changed, v = imgui.checkbox(label, getattr(c, name))
            self._keep(f"toggle {name}")
            if changed:
                setattr(c, name, v)
            if i % 3 != 2 and i != len(toggles) - 1:
                imgui.same_line(spacing=14)
        if imgui.button("reset (R)"):
            c.reset = True
        self._keep("reset")
        imgui.same_line()
        if imgui.button("stop recording (F9)" if c.recording else "record mp4 (F9)"):
            c.recording = not c.recording
        self._keep("record")
        imgui.same_line()
        if imgui.button("keys"):
            self.help = not self.help

    def _figures(self, fig: Figures) -> None:
        for i, line in enumerate(fig.lines()):
            if i == 0 and not fig.realtime:
                imgui.push_style_color(imgui.Col_.text, _WARN)
                imgui.text_wrapped(line)
                imgui.pop_style_color()
            else:
                imgui.text_wrapped(line)
        self._keep("figures")
