"""Control panels: noise, one panel per method slot (generated from the registry), colouring.

A method panel has one editor per :class:`carpal_denoise.registry.Param`: a labelled slider
spanning the parameter's range (log-spaced travel for ``scale='log'``), a check box for
``bool``, a combo box for ``choice``, and an *auto* box for optional parameters.  No
parameter name or range is written here.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QValidator
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)
from superqt import QDoubleSlider, QLabeledDoubleSlider, QLabeledSlider

from carpal_denoise.evaluation.noise import NOISE_MODELS
from carpal_denoise.registry import Param, load_errors

from .state import COLOR_MODES, COLORMAPS, MAX_DRAWS, NOISE_MAX, TRUTH_MODES, NoiseSettings, Slot

__all__ = ["ColorPanel", "MethodPanel", "NoisePanel", "ParamEditor", "PluginErrors", "ReportPanel",
           "make_editor"]

# Slider positions per decade on a log scale.
_LOG_STEPS = 200


class SciSpinBox(QDoubleSpinBox):
    """A spin box that shows four significant digits (``1e-10``, ``0.35``, ``120``)."""

    def __init__(self, parent: QWidget | None = None):
        super().__init__(parent)
        self.setDecimals(30)  # internal rounding only; the text is formatted below
        self.setStepType(QDoubleSpinBox.StepType.AdaptiveDecimalStepType)

    def textFromValue(self, value: float) -> str:  # noqa: N802 - Qt API
        return f"{value:.4g}"

    def valueFromText(self, text: str) -> float:  # noqa: N802 - Qt API
        try:
            return float(text)
        except ValueError:
            return self.value()

    def validate(self, text: str, pos: int):
        try:
            v = float(text)
        except ValueError:
            return QValidator.State.Intermediate, text, pos
        ok = self.minimum() <= v <= self.maximum()
        return (QValidator.State.Acceptable if ok else QValidator.State.Intermediate), text, pos

    def stepBy(self, steps: int) -> None:  # noqa: N802 - Qt API
        # One step is a tenth of a decade, matching the log slider; whole numbers move by 1 at least.
        v = self.value()
        new = v * 10 ** (0.1 * steps)
        if self.decimals() == 0:
            new = max(round(new), v + 1) if steps > 0 else min(round(new), v - 1)
        self.setValue(min(max(new, self.minimum()), self.maximum()))


def _decimals(low: float, high: float) -> int:
    """Decimals that resolve about a thousandth of the span."""
    span = max(high - low, 1e-12)
    return max(0, min(8, 3 - int(math.floor(math.log10(span)))))


class ParamEditor(QWidget):
    """Editor of one registry parameter; emits :attr:`changed` with a valid value.

    Parameters
    ----------
    param : Param
    parent : QWidget, optional
    """

    changed = Signal(object)

    def __init__(self, param: Param, parent: QWidget | None = None):
        super().__init__(parent)
        self.param = param
        self._quiet = False
        row = QHBoxLayout(self)
        row.setContentsMargins(0, 0, 0, 0)
        self.auto: QCheckBox | None = None
        self.slider = None
        self.spin: SciSpinBox | None = None
        self.check: QCheckBox | None = None
        self.combo: QComboBox | None = None
        p = param
        if p.kind == "bool":
            self.check = QCheckBox(self)
            self.check.toggled.connect(self._emit)
            row.addWidget(self.check)
        elif p.kind == "choice":
            self.combo = QComboBox(self)
            self.combo.addItems(list(p.choices))
            self.combo.currentTextChanged.connect(self._emit)
            row.addWidget(self.combo)
        elif p.kind == "int" and p.scale == "linear":
            self.slider = QLabeledSlider(Qt.Orientation.Horizontal, self)
            self.slider.setRange(int(p.low), int(p.high))
            self.slider.valueChanged.connect(self._emit)
            row.addWidget(self.slider)
        elif p.scale == "linear":
            self.slider = QLabeledDoubleSlider(Qt.Orientation.Horizontal, self)
            self.slider.setRange(float(p.low), float(p.high))
            self.slider.setDecimals(_decimals(p.low, p.high))
            self.slider.valueChanged.connect(self._emit)
            row.addWidget(self.slider)
        else:  # log scale: the slider moves the exponent, the spin box shows the value
            self.slider = QDoubleSlider(Qt.Orientation.Horizontal, self)
            lo, hi = math.log10(p.low), math.log10(p.high)
            self.slider.setRange(lo, hi)
            self.slider.setSingleStep((hi - lo) / max(1, round(_LOG_STEPS * (hi - lo))))
            self.spin = SciSpinBox(self)
            self.spin.setRange(float(p.low), float(p.high))
            self.spin.setKeyboardTracking(False)
            if p.kind == "int":
                self.spin.setDecimals(0)
            self.slider.valueChanged.connect(self._from_log_slider)
            self.spin.valueChanged.connect(self._from_spin)
            row.addWidget(self.slider, 1)
            row.addWidget(self.spin)
        if p.optional:
            self.auto = QCheckBox("auto", self)
            self.auto.setToolTip("derive the value automatically")
            self.auto.toggled.connect(self._auto_toggled)
            row.addWidget(self.auto)
        if p.kind in ("float", "int"):
            # Mid-range start, the explicit value of an optional parameter left on auto.
            mid = math.sqrt(p.low * p.high) if p.scale == "log" else (p.low + p.high) / 2
            self.set_value(int(round(mid)) if p.kind == "int" else mid)
        self.setToolTip(f"{p.describe()}\n{p.help}".strip())

    # ------------------------------------------------------------- values
    def value(self) -> Any:
        """The current value, valid for the parameter (``None`` when *auto*)."""
        p = self.param
        if self.auto is not None and self.auto.isChecked():
            return None
        if self.check is not None:
            return self.check.isChecked()
        if self.combo is not None:
            return self.combo.currentText()
        if self.spin is not None:
            v = self.spin.value()
        else:
            v = self.slider.value()
        v = min(max(float(v), float(p.low)), float(p.high))
        return int(round(v)) if p.kind == "int" else v

    def set_value(self, value: Any) -> None:
        """Show ``value`` without emitting :attr:`changed`."""
        self._quiet = True
        try:
            p = self.param
            if self.auto is not None:
                self.auto.setChecked(value is None)
                self._set_enabled_parts(value is not None)
            if value is None:
                return
            if self.check is not None:
                self.check.setChecked(bool(value))
            elif self.combo is not None:
                self.combo.setCurrentText(str(value))
            elif self.spin is not None:
                self.spin.setValue(float(value))
                self.slider.setValue(math.log10(max(float(value), p.low)))
            else:
                self.slider.setValue(value)
        finally:
            self._quiet = False

    def _set_enabled_parts(self, on: bool) -> None:
        for w in (self.slider, self.spin, self.check, self.combo):
            if w is not None:
                w.setEnabled(on)

    # ------------------------------------------------------------- slots
    def _emit(self, *_):
        if not self._quiet:
            self.changed.emit(self.value())

    def _from_log_slider(self, exponent: float) -> None:
        if self._quiet:
            return
        self._quiet = True
        try:
            self.spin.setValue(10.0 ** exponent)
        finally:
            self._quiet = False
        self._emit()

    def _from_spin(self, value: float) -> None:
        if self._quiet:
            return
        self._quiet = True
        try:
            self.slider.setValue(math.log10(max(value, self.param.low)))
        finally:
            self._quiet = False
        self._emit()

    def _auto_toggled(self, on: bool) -> None:
        self._set_enabled_parts(not on)
        self._emit()


def make_editor(param: Param, parent: QWidget | None = None) -> ParamEditor:
    """The editor widget of a registry parameter."""
    return ParamEditor(param, parent)


class MethodPanel(QGroupBox):
    """Controls of one slot: enable, preset, one editor per parameter, reset.

    Signals
    -------
    edited(key)
        A parameter or the preset changed (the slot is already updated).
    toggled_slot(key, enabled)
    tune_requested(key)
        The *Tune* button was pressed (:func:`carpal_denoise.experiments.tune.tune_steps` from the preset).
    """

    edited = Signal(str)
    toggled_slot = Signal(str, bool)
    tune_requested = Signal(str)

    def __init__(self, slot: Slot, parent: QWidget | None = None):
        super().__init__(parent)
        self.slot = slot
        spec = slot.spec
        title = spec.label if slot.method != "none" else "Noisy input"
        self.setTitle(title.replace("&", "&&"))  # a single & would mark a mnemonic
        self.setToolTip(spec.summary)
        self.setCheckable(True)
        self.setChecked(slot.enabled)
        self.toggled.connect(lambda on: self.toggled_slot.emit(self.slot.key, on))
        form = QFormLayout(self)
        form.setFieldGrowthPolicy(QFormLayout.FieldGrowthPolicy.AllNonFixedFieldsGrow)
        top = QHBoxLayout()
        self.preset = QComboBox(self)
        self.preset.addItems(list(spec.presets))
        self.preset.setCurrentText(slot.preset)
        self.preset.currentTextChanged.connect(self._preset_changed)
        self.reset_button = QPushButton("Reset", self)
        self.reset_button.setToolTip("back to the preset's values")
        self.reset_button.clicked.connect(self._reset)
        self.tune_button = QPushButton("Tune", self)
        self.tune_button.setToolTip(
            "search the registry ranges for the lowest Ef on a tuning noise seed distinct "
            "from the one shown (carpal_denoise.experiments.tune), then apply the values found")
        self.tune_button.clicked.connect(lambda: self.tune_requested.emit(self.slot.key))
        top.addWidget(self.preset, 1)
        top.addWidget(self.reset_button)
        top.addWidget(self.tune_button)
        if spec.params or len(spec.presets) > 1:
            form.addRow("preset", top)
        else:  # nothing to set (the noisy input): no preset row
            self.preset.hide()
            self.reset_button.hide()
            self.tune_button.hide()
        self.editors: dict[str, ParamEditor] = {}
        for p in spec.params:
            ed = make_editor(p, self)
            ed.changed.connect(lambda v, name=p.name: self._param_changed(name, v))
            label = QLabel(p.name, self)
            label.setToolTip(ed.toolTip())
            form.addRow(label, ed)
            self.editors[p.name] = ed
        self.tune_label = QLabel("", self)
        self.tune_label.setWordWrap(True)
        self.tune_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.tune_label.hide()
        form.addRow(self.tune_label)
        self.refresh()

    def set_tuning(self, running: bool) -> None:
        """Show that a search runs (the button cancels it then)."""
        self.tune_button.setText("Stop tuning" if running else "Tune")
        if running:
            self.show_tuned("tuning…")

    def show_tuned(self, text: str) -> None:
        """Show what the last search found (empty: hide the line)."""
        self.tune_label.setText(text)
        self.tune_label.setVisible(bool(text))

    def apply_values(self, values: dict) -> None:
        """Set parameters (a tuned set) on the slot and the editors, without emitting."""
        for name, v in values.items():
            self.slot.set_value(name, v)
        self.refresh()

    def refresh(self) -> None:
        """Show the slot's current values."""
        values = self.slot.values()
        self.preset.blockSignals(True)
        self.preset.setCurrentText(self.slot.preset)
        self.preset.blockSignals(False)
        for name, ed in self.editors.items():
            ed.set_value(values[name])

    def _param_changed(self, name: str, value) -> None:
        self.slot.set_value(name, value)
        self.edited.emit(self.slot.key)

    def _preset_changed(self, preset: str) -> None:
        self.slot.set_preset(preset)
        self.refresh()
        self.edited.emit(self.slot.key)

    def _reset(self) -> None:
        self.slot.reset()
        self.refresh()
        self.edited.emit(self.slot.key)


class NoisePanel(QGroupBox):
    """Noise level (spin box and slider, quick 0.5 and 0.7), model, seed and number of seeds."""

    changed = Signal(object)  # NoiseSettings

    def __init__(self, noise: NoiseSettings, parent: QWidget | None = None):
        super().__init__("Noise", parent)
        self._quiet = False
        form = QFormLayout(self)
        self.level = QLabeledDoubleSlider(Qt.Orientation.Horizontal, self)
        self.level.setRange(0.0, NOISE_MAX)
        self.level.setDecimals(2)
        self.level.setSingleStep(0.01)
        self.level.setToolTip("standard deviation as a multiple of the mean edge length")
        self.level.valueChanged.connect(self._emit)
        form.addRow("level", self.level)
        quick = QHBoxLayout()
        self.quick_buttons = []
        for v in (0.5, 0.7):
            b = QPushButton(f"{v:g}", self)
            b.clicked.connect(lambda _=False, v=v: self.level.setValue(v))
            quick.addWidget(b)
            self.quick_buttons.append(b)
        form.addRow("quick", quick)
        self.model = QComboBox(self)
        for name, text in NOISE_MODELS.items():
            self.model.addItem(name)
            self.model.setItemData(self.model.count() - 1, text, Qt.ItemDataRole.ToolTipRole)
        self.model.currentTextChanged.connect(self._emit)
        form.addRow("model", self.model)
        self.seed = QSpinBox(self)
        self.seed.setRange(0, 2**31 - 1)
        self.seed.setKeyboardTracking(False)
        self.seed.valueChanged.connect(self._emit)
        form.addRow("seed", self.seed)
        self.draws = QSpinBox(self)
        self.draws.setRange(1, MAX_DRAWS)
        self.draws.setKeyboardTracking(False)
        self.draws.setToolTip("noise draws per method, seeds seed … seed + N − 1: the views show "
                              "the first, the table mean ± sd over all of them")
        self.draws.valueChanged.connect(self._emit)
        form.addRow("seeds", self.draws)
        self.set_noise(noise)

    def noise(self) -> NoiseSettings:
        return NoiseSettings(self.level.value(), self.model.currentText(), self.seed.value(),
                             self.draws.value())

    def set_noise(self, noise: NoiseSettings) -> None:
        """Show ``noise`` without emitting :attr:`changed`."""
        self._quiet = True
        try:
            self.level.setValue(noise.level)
            self.model.setCurrentText(noise.model)
            self.seed.setValue(noise.seed)
            self.draws.setValue(noise.draws)
        finally:
            self._quiet = False

    def _emit(self, *_):
        if not self._quiet:
            self.changed.emit(self.noise())


class ColorPanel(QGroupBox):
    """Surface colouring, colormap and the shared colour range (automatic or fixed)."""

    changed = Signal()

    def __init__(self, parent: QWidget | None = None):
        super().__init__("Colouring", parent)
        form = QFormLayout(self)
        self.mode = QComboBox(self)
        for key in TRUTH_MODES:
            self.mode.addItem(COLOR_MODES[key] or "shaded", key)
        self._wanted: str | None = None  # asked for by set_mode, maybe not offered yet
        self.mode.currentIndexChanged.connect(self.changed)
        self.mode.activated.connect(lambda _i: setattr(self, "_wanted", self.mode_key()))
        form.addRow("colour", self.mode)
        self.cmap = QComboBox(self)
        self.cmap.addItems(list(COLORMAPS))
        self.cmap.currentTextChanged.connect(self.changed)
        form.addRow("colormap", self.cmap)
        self.auto = QCheckBox("automatic", self)
        self.auto.setChecked(True)
        self.auto.toggled.connect(self._auto_toggled)
        self.fit = QPushButton("Fit now", self)
        self.fit.setToolTip("fit the automatic range to the views shown (it holds while tuning)")
        self.fit.clicked.connect(self.changed)
        auto_row = QHBoxLayout()
        auto_row.addWidget(self.auto)
        auto_row.addWidget(self.fit)
        form.addRow("range", auto_row)
        rng = QHBoxLayout()
        self.low = QDoubleSpinBox(self)
        self.high = QDoubleSpinBox(self)
        for s in (self.low, self.high):
            s.setDecimals(4)
            s.setRange(0.0, 1e9)
            s.setStepType(QDoubleSpinBox.StepType.AdaptiveDecimalStepType)
            s.setKeyboardTracking(False)
            s.setEnabled(False)
            s.valueChanged.connect(self._range_edited)
            rng.addWidget(s)
        form.addRow("min / max", rng)
        # The two methods the *difference* colouring compares (shown in that mode only).
        self.diff_a = QComboBox(self)
        self.diff_b = QComboBox(self)
        diff = QHBoxLayout()
        for c in (self.diff_a, self.diff_b):
            c.currentIndexChanged.connect(self._pair_edited)
            diff.addWidget(c)
        self.diff_row = QWidget(self)
        self.diff_row.setLayout(diff)
        diff.setContentsMargins(0, 0, 0, 0)
        form.addRow("compare", self.diff_row)
        self._form = form
        self.mode.currentIndexChanged.connect(self._show_pair_row)
        self._show_pair_row()

    def _show_pair_row(self, *_):
        form_visible = self.mode_key() == "difference"
        self._form.setRowVisible(self.diff_row, form_visible)

    def _pair_edited(self, *_):
        if self.mode_key() == "difference":
            self.changed.emit()

    def set_methods(self, items) -> None:
        """Offer ``items`` (``[(slot key, title)]``) to compare; keeps the choice when offered."""
        items = list(items)
        keys = [k for k, _ in items]
        old = self.pair()
        for i, c in enumerate((self.diff_a, self.diff_b)):
            c.blockSignals(True)
            c.clear()
            for key, title in items:
                c.addItem(title, key)
            want = old[i] if old and old[i] in keys else keys[min(i, len(keys) - 1)] if keys else None
            if want is not None:
                c.setCurrentIndex(keys.index(want))
            c.blockSignals(False)

    def pair(self) -> tuple[str, str] | None:
        """The two slot keys compared, or ``None`` when none are offered."""
        a, b = self.diff_a.currentData(), self.diff_b.currentData()
        return (a, b) if a is not None and b is not None else None

    def set_pair(self, a: str, b: str) -> None:
        """Compare slots ``a`` and ``b`` (both must be offered)."""
        for c, key in ((self.diff_a, a), (self.diff_b, b)):
            i = c.findData(key)
            if i < 0:
                raise KeyError(key)
            c.setCurrentIndex(i)

    def set_state(self, mode: str, cmap: str, clim, pair) -> None:
        """Show a colouring (undo, redo) without emitting :attr:`changed`."""
        self.blockSignals(True)
        try:
            self.set_mode(mode)
            self.cmap.setCurrentText(cmap)
            self.auto.setChecked(clim is None)
            if clim is not None:
                self.show_clim(clim)
            if pair:
                with contextlib.suppress(KeyError):
                    self.set_pair(*pair)
        finally:
            self.blockSignals(False)
        self._show_pair_row()

    def mode_key(self) -> str:
        return self.mode.currentData()

    def set_mode(self, key: str) -> None:
        """Select colouring ``key``; one not offered now is selected once it is."""
        self._wanted = key
        i = self.mode.findData(key)
        if i >= 0:
            self.mode.setCurrentIndex(i)

    def modes(self) -> list[str]:
        """The colourings offered now."""
        return [self.mode.itemData(i) for i in range(self.mode.count())]

    def set_modes(self, keys) -> None:
        """Offer only ``keys`` of :data:`COLOR_MODES` (a real scan has no error colouring).

        The current colouring is kept when offered, else the first non-shaded one.
        """
        keys = list(keys)
        if keys == self.modes():
            return
        current = self._wanted if self._wanted in keys else self.mode_key()
        self.mode.blockSignals(True)
        self.mode.clear()
        for key in keys:
            self.mode.addItem(COLOR_MODES[key] or "shaded", key)
        pick = current if current in keys else next((k for k in keys if k != "shaded"), keys[0])
        self.mode.setCurrentIndex(keys.index(pick))
        self.mode.blockSignals(False)
        self.changed.emit()

    def user_clim(self) -> tuple[float, float] | None:
        if self.auto.isChecked():
            return None
        return self.low.value(), self.high.value()

    def show_clim(self, clim: tuple[float, float]) -> None:
        """Display the range in force (automatic ranges update the boxes)."""
        for s, v in ((self.low, clim[0]), (self.high, clim[1])):
            s.blockSignals(True)
            s.setValue(v)
            s.blockSignals(False)

    def _auto_toggled(self, on: bool) -> None:
        self.low.setEnabled(not on)
        self.high.setEnabled(not on)
        self.fit.setEnabled(on)
        self.changed.emit()

    def _range_edited(self, *_):
        if not self.auto.isChecked():
            self.changed.emit()


class ReportPanel(QWidget):
    """Read-only mesh report (:func:`carpal_denoise.mesh.validate.mesh_report`)."""

    def __init__(self, parent: QWidget | None = None):
        super().__init__(parent)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        self.text = QPlainTextEdit(self)
        self.text.setReadOnly(True)
        lay.addWidget(self.text)

    def show_report(self, title: str, lines: list[str]) -> None:
        self.text.setPlainText("\n".join([title, ""] + lines))


class PluginErrors(QLabel):
    """One line per method plug-in that failed to load (:func:`~carpal_denoise.registry.load_errors`);
    hidden when every plug-in loaded."""

    def __init__(self, parent: QWidget | None = None):
        super().__init__(parent)
        self.errors = load_errors()
        self.setWordWrap(True)
        self.setTextFormat(Qt.TextFormat.PlainText)
        self.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.setStyleSheet("color: #e8a33d;")
        self.setText("\n".join(f"method plug-in {name!r} failed to load: {reason}"
                                for name, reason in self.errors.items()))
        if not self.errors:
            self.hide()  # (not setVisible(True) otherwise: that would open it as a window)
