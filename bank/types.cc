#include "bank/types.h"

// The data-model types are plain structs; this file anchors the library target so that
// the bank module always has at least one translation unit.
namespace traceflow::bank {}
