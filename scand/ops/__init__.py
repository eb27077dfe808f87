"""Operations: logging set-up (and, beside it, what running scand as a service needs)."""
