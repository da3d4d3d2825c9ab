"""The console's widgets, grouped by area: the floor, the tables, the Gantt chart, the log."""

from .floor import FloorMap
from .gantt import GanttChart
from .log import EventLogView
from .tables import AgentsTable, HoldsNote, JobsTable, ResourcesTable, RobotsTable

__all__ = ["AgentsTable", "EventLogView", "FloorMap", "GanttChart", "HoldsNote", "JobsTable", "ResourcesTable",
           "RobotsTable"]
