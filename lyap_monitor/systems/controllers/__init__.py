"""Controller laws of a user's closed loop, one module each, behind `law.Law` (``docs/controllers.md``)."""
