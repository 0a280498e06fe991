"""The live metric table: a Qt model over the slots' CSV rows, sortable, best highlighted.

With several noise draws (seeds) a row holds every draw's CSV row; each cell shows
the mean ± sd over the draws in so far, and the method cell says how many are in.  A
cell is highlighted as best only when its lead over the runner-up beats the paired
spread over the draws (:func:`carpal_denoise.evaluation.stats.paired_best`); a best
on a single draw is highlighted with a marker (:data:`SINGLE_MARK`) and a tooltip
saying so.
"""

from __future__ import annotations

import math
from typing import Any

from PySide6.QtCore import QAbstractTableModel, QModelIndex, QSortFilterProxyModel, Qt
from PySide6.QtGui import QBrush, QColor, QFont
from PySide6.QtWidgets import QAbstractItemView, QHeaderView, QTableView, QWidget

from .state import column_stats

__all__ = ["COLUMNS", "SINGLE_MARK", "MetricTableModel", "MetricTable", "ranked_columns"]

#: (CSV key, header, format, what is best: 'min', 'absmin' or None).
COLUMNS = (
    ("method", "method", "{}", None),
    ("preset", "preset", "{}", None),
    ("Eo_deg", "Eo (deg)", "{:.3f}", "min"),
    ("Ef", "Ef", "{:.4g}", "min"),
    ("Q", "Q", "{:.4f}", "min"),
    ("mean_dist", "mean dist", "{:.3e}", "min"),
    ("hausdorff", "max dist", "{:.3e}", "min"),
    ("volume_change", "volume change", "{:+.3%}", "absmin"),
    ("flipped", "flipped", "{:d}", "min"),
    ("seconds", "seconds", "{:.3f}", "min"),
    ("iterations", "iterations", "{:d}", None),
)
#: The role holding a cell's raw value (for sorting and tests).
RAW_ROLE = Qt.ItemDataRole.UserRole
BEST_BRUSH = QBrush(QColor("#2e7d32"))
RUNNING = "…"
#: Appended to a best found on one noise draw only (its spread is unknown).
SINGLE_MARK = " ¹"
SINGLE_TIP = ("best on a single noise draw: the lead over the runner-up cannot be checked "
              "against the spread over seeds (set seeds > 1)")
#: Formats of the mean and sd of integer columns over several draws.
_INT_STATS = "{:.1f}"


def ranked_columns() -> list[tuple[str, str | None]]:
    """``[(CSV column, how it is ranked)]`` of the metric columns (for the summary CSV)."""
    return [(name, best) for name, _, _, best in COLUMNS[2:]]


class MetricTableModel(QAbstractTableModel):
    """One row per slot: its label and, as they finish, its draws' CSV rows.

    Rows keep the slot order; :meth:`set_slots` sets the rows, :meth:`set_result`
    fills one with a single row, :meth:`add_draw` adds one draw's row (rows update as
    each draw is measured), :meth:`set_draws` sets them all, and :meth:`clear_result`
    marks a row running again.  :meth:`set_expected` says how many draws a slot runs.
    """

    def __init__(self, parent=None):
        super().__init__(parent)
        self._keys: list[str] = []
        self._labels: dict[str, tuple[str, str]] = {}
        self._rows: dict[str, list[dict]] = {}
        self._expected = 1
        self._stats: dict[int, dict[str, tuple[float, float, int]]] = {}
        self._verdicts: dict[int, object] = {}
        self._best: dict[int, set[str]] = {}
        self._single: dict[int, set[str]] = {}

    # ------------------------------------------------------------- editing
    def set_slots(self, slots: list[tuple[str, str, str]]) -> None:
        """Rows ``(key, method, preset)``; results of kept keys stay."""
        self.beginResetModel()
        self._keys = [k for k, _, _ in slots]
        self._labels = {k: (m, p) for k, m, p in slots}
        self._rows = {k: r for k, r in self._rows.items() if k in self._labels}
        self._update_best()
        self.endResetModel()

    def set_expected(self, draws: int) -> None:
        """The number of noise draws each slot runs (the row titles count them)."""
        self._expected = max(1, int(draws))
        self._changed_all()

    @property
    def expected(self) -> int:
        return self._expected

    def set_label(self, key: str, method: str, preset: str) -> None:
        if key in self._labels:
            self._labels[key] = (method, preset)
            self._changed_row(key)

    def set_result(self, key: str, row: dict) -> None:
        """One finished draw is the whole result of ``key``."""
        self.set_draws(key, [row])

    def set_draws(self, key: str, rows: list[dict]) -> None:
        """Every draw's CSV row of ``key``."""
        if key not in self._labels or not rows:
            return
        self._rows[key] = [dict(r) for r in rows]
        self._labels[key] = (rows[0]["method"], rows[0]["preset"])
        self._update_best()
        self._changed_all()

    def add_draw(self, key: str, row: dict) -> None:
        """One more draw of ``key`` measured (the first one starts the row afresh)."""
        if key not in self._labels:
            return
        have = self._rows.get(key, [])
        self.set_draws(key, [*have, row] if have else [row])

    def clear_result(self, key: str | None = None) -> None:
        """Mark one row (or all rows) as running."""
        if key is None:
            self._rows.clear()
        else:
            self._rows.pop(key, None)
        self._update_best()
        self._changed_all()

    def rows(self) -> list[dict]:
        """Finished CSV rows in slot order (every draw of a slot, in seed order)."""
        return [r for k in self._keys if k in self._rows for r in self._rows[k]]

    def draws(self, key: str) -> list[dict]:
        """The draws of ``key`` in so far."""
        return list(self._rows.get(key, []))

    def key_at(self, row: int) -> str:
        return self._keys[row]

    # ------------------------------------------------------------- internals
    def _changed_row(self, key: str) -> None:
        r = self._keys.index(key)
        self.dataChanged.emit(self.index(r, 0), self.index(r, len(COLUMNS) - 1))

    def _changed_all(self) -> None:
        if self._keys:
            self.dataChanged.emit(self.index(0, 0),
                                  self.index(len(self._keys) - 1, len(COLUMNS) - 1))

    def _update_best(self) -> None:
        self._stats, self._verdicts, self._best, self._single = {}, {}, {}, {}
        for c, (name, _, _, best) in enumerate(COLUMNS):
            if c <= 1:
                continue
            stats, verdict = column_stats(self._rows, name, best)
            self._stats[c] = stats
            if verdict is None or verdict.best is None:
                continue
            self._verdicts[c] = verdict
            if verdict.decided:
                self._best[c] = {verdict.best}
            elif verdict.single:
                self._best[c] = {verdict.best}
                self._single[c] = {verdict.best}

    def is_best(self, row: int, column: int) -> bool:
        """Highlighted as best (its lead beats the paired spread, or a single draw)."""
        return self._keys[row] in self._best.get(column, ())

    def is_single(self, row: int, column: int) -> bool:
        """Highlighted as best on a single draw (marked with :data:`SINGLE_MARK`)."""
        return self._keys[row] in self._single.get(column, ())

    def verdict(self, column: int):
        """The :class:`~carpal_denoise.evaluation.stats.Verdict` of a column, if ranked."""
        return self._verdicts.get(column)

    # ------------------------------------------------------------- Qt model API
    def rowCount(self, parent=QModelIndex()) -> int:  # noqa: B008, N802 - Qt API
        return 0 if parent.isValid() else len(self._keys)

    def columnCount(self, parent=QModelIndex()) -> int:  # noqa: B008, N802 - Qt API
        return 0 if parent.isValid() else len(COLUMNS)

    def headerData(self, section, orientation, role=Qt.ItemDataRole.DisplayRole):  # noqa: N802
        if orientation == Qt.Orientation.Horizontal and role == Qt.ItemDataRole.ToolTipRole:
            if self._expected > 1 and section > 1:
                return (f"mean ± sd over {self._expected} noise draws; green: best, its lead "
                        "over the runner-up beats the paired spread (sd over seeds of their "
                        "per-seed difference)")
            return None
        if role != Qt.ItemDataRole.DisplayRole:
            return None
        if orientation == Qt.Orientation.Horizontal:
            return COLUMNS[section][1]
        return str(section + 1)

    def raw(self, row: int, column: int) -> Any:
        """The cell's value: the label, the value of a single draw, or the mean over draws."""
        key = self._keys[row]
        name = COLUMNS[column][0]
        if name in ("method", "preset"):
            return self._labels[key][0 if name == "method" else 1]
        rows = self._rows.get(key)
        if not rows:
            return None
        if len(rows) == 1:
            return rows[0][name]
        return self._stats[column][key][0] if key in self._stats.get(column, {}) else math.nan

    def text(self, row: int, column: int) -> str:
        """What the cell shows."""
        key = self._keys[row]
        value = self.raw(row, column)
        fmt = COLUMNS[column][2]
        if column == 0 and self._expected > 1:
            have = len(self._rows.get(key, []))
            return f"{value} ({have}/{self._expected} draws)"
        if value is None:
            return RUNNING
        if isinstance(value, float) and math.isnan(value):
            return "n/a"
        rows = self._rows.get(key, [])
        if column > 1 and len(rows) > 1:
            mean, sd, n = self._stats[column][key]
            f = _INT_STATS if fmt == "{:d}" else fmt
            sd_fmt = f.replace("+", "")
            text = f.format(mean) if math.isnan(sd) else f"{f.format(mean)} ± {sd_fmt.format(sd)}"
            if n < len(rows):
                text += f" ({n}/{len(rows)} ok)"
        else:
            try:
                text = fmt.format(value)
            except (ValueError, TypeError):
                text = str(value)
        if self.is_single(row, column):
            text += SINGLE_MARK
        return text

    def data(self, index, role=Qt.ItemDataRole.DisplayRole):
        if not index.isValid():
            return None
        r, c = index.row(), index.column()
        if role == Qt.ItemDataRole.DisplayRole:
            return self.text(r, c)
        value = self.raw(r, c)
        if role == RAW_ROLE:
            if value is None or (isinstance(value, float) and math.isnan(value)):
                return math.inf if c > 1 else ""  # unfinished rows sort last
            return value
        if role == Qt.ItemDataRole.TextAlignmentRole and c > 1:
            return int(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
        if role == Qt.ItemDataRole.BackgroundRole and self.is_best(r, c):
            return BEST_BRUSH
        if role == Qt.ItemDataRole.FontRole and self.is_best(r, c):
            f = QFont()
            f.setBold(True)
            return f
        if role == Qt.ItemDataRole.ToolTipRole:
            if c <= 1:
                rows = self._rows.get(self._keys[r])
                if not rows:
                    return None
                seeds = ", ".join(str(x["seed"]) for x in rows)
                return rows[0]["params"] + (f"\nseeds {seeds}" if len(rows) > 1 else "")
            if self.is_single(r, c):
                return SINGLE_TIP
            v = self._verdicts.get(c)
            if self.is_best(r, c) and v is not None:
                return "best: " + v.describe()
            if v is not None and v.best == self._keys[r]:
                return "lowest mean, not marked: " + v.describe()
        return None


class MetricTable(QTableView):
    """Sortable view of a :class:`MetricTableModel` (click a header to sort)."""

    def __init__(self, model: MetricTableModel, parent: QWidget | None = None):
        super().__init__(parent)
        self.source = model
        self.proxy = QSortFilterProxyModel(self)
        self.proxy.setSourceModel(model)
        self.proxy.setSortRole(RAW_ROLE)
        self.setModel(self.proxy)
        self.setSortingEnabled(True)
        self.sortByColumn(-1, Qt.SortOrder.AscendingOrder)  # slot order until a header click
        self.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.verticalHeader().setVisible(False)
        self.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.setAlternatingRowColors(True)
