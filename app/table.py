"""The live metric table: a Qt model over the slots' CSV rows, sortable, best highlighted."""

from __future__ import annotations

import math
from typing import Any

from PySide6.QtCore import QAbstractTableModel, QModelIndex, QSortFilterProxyModel, Qt
from PySide6.QtGui import QBrush, QColor, QFont
from PySide6.QtWidgets import QAbstractItemView, QHeaderView, QTableView, QWidget

__all__ = ["COLUMNS", "MetricTableModel", "MetricTable"]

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


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v))


class MetricTableModel(QAbstractTableModel):
    """One row per slot: its label and, once finished, its CSV row.

    Rows keep the slot order; :meth:`set_slots` sets the rows, :meth:`set_result`
    fills one (rows update as each method finishes) and :meth:`clear_result` marks it
    running again.
    """

    def __init__(self, parent=None):
        super().__init__(parent)
        self._keys: list[str] = []
        self._labels: dict[str, tuple[str, str]] = {}
        self._rows: dict[str, dict] = {}
        self._best: dict[int, set[str]] = {}

    # ------------------------------------------------------------- editing
    def set_slots(self, slots: list[tuple[str, str, str]]) -> None:
        """Rows ``(key, method, preset)``; results of kept keys stay."""
        self.beginResetModel()
        self._keys = [k for k, _, _ in slots]
        self._labels = {k: (m, p) for k, m, p in slots}
        self._rows = {k: r for k, r in self._rows.items() if k in self._labels}
        self._update_best()
        self.endResetModel()

    def set_label(self, key: str, method: str, preset: str) -> None:
        if key in self._labels:
            self._labels[key] = (method, preset)
            self._changed_row(key)

    def set_result(self, key: str, row: dict) -> None:
        if key not in self._labels:
            return
        self._rows[key] = dict(row)
        self._labels[key] = (row["method"], row["preset"])
        self._update_best()
        self._changed_all()

    def clear_result(self, key: str | None = None) -> None:
        """Mark one row (or all rows) as running."""
        if key is None:
            self._rows.clear()
        else:
            self._rows.pop(key, None)
        self._update_best()
        self._changed_all()

    def rows(self) -> list[dict]:
        """Finished CSV rows in slot order."""
        return [self._rows[k] for k in self._keys if k in self._rows]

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
        self._best = {}
        for c, (name, _, _, best) in enumerate(COLUMNS):
            if best is None:
                continue
            # The noisy input (method none) is the reference, not a contender.
            vals = {k: r[name] for k, r in self._rows.items()
                    if r["method"] != "none" and _is_number(r[name])}
            if len(vals) < 2:
                continue
            score = {k: abs(v) if best == "absmin" else v for k, v in vals.items()}
            top = min(score.values())
            self._best[c] = {k for k, v in score.items() if v == top}

    def is_best(self, row: int, column: int) -> bool:
        return self._keys[row] in self._best.get(column, ())

    # ------------------------------------------------------------- Qt model API
    def rowCount(self, parent=QModelIndex()) -> int:  # noqa: B008, N802 - Qt API
        return 0 if parent.isValid() else len(self._keys)

    def columnCount(self, parent=QModelIndex()) -> int:  # noqa: B008, N802 - Qt API
        return 0 if parent.isValid() else len(COLUMNS)

    def headerData(self, section, orientation, role=Qt.ItemDataRole.DisplayRole):  # noqa: N802
        if role != Qt.ItemDataRole.DisplayRole:
            return None
        if orientation == Qt.Orientation.Horizontal:
            return COLUMNS[section][1]
        return str(section + 1)

    def raw(self, row: int, column: int) -> Any:
        key = self._keys[row]
        name = COLUMNS[column][0]
        if name in ("method", "preset"):
            return self._labels[key][0 if name == "method" else 1]
        r = self._rows.get(key)
        return None if r is None else r[name]

    def data(self, index, role=Qt.ItemDataRole.DisplayRole):
        if not index.isValid():
            return None
        r, c = index.row(), index.column()
        value = self.raw(r, c)
        if role == Qt.ItemDataRole.DisplayRole:
            if value is None:
                return RUNNING
            if isinstance(value, float) and math.isnan(value):
                return "n/a"
            try:
                return COLUMNS[c][2].format(value)
            except (ValueError, TypeError):
                return str(value)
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
        if role == Qt.ItemDataRole.ToolTipRole and c <= 1:
            row = self._rows.get(self._keys[r])
            return None if row is None else row["params"]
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
