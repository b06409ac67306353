"""Scene storage and import (archives in the 7-Scenes and TUM layouts)."""
